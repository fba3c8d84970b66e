"""One simulated aircraft: dynamics + atmosphere + autopilot + mission, stepped in simulated time.

This is the object the MAVLink endpoint wraps. It owns no sockets and reads no clock: the caller
advances it with `step()` and reads `snapshot()`. Frames: local NED at the home position
(metres), quaternions scalar-first [w, x, y, z] rotating body vectors into NED.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import pymap3d

from swarm_companion.frames import GeoOrigin

from . import autopilot as ap
from .aerosonde import DEFAULT, AerosondeParams
from .atmosphere import Atmosphere, AtmosphereConfig, Turbulence
from .dynamics import (
    AUX_ALPHA,
    AUX_AX,
    AUX_AY,
    AUX_AZ,
    AUX_BETA,
    AUX_VA,
    E0,
    E3,
    N_AUX,
    N_STATE,
    PD,
    PE,
    PN,
    P,
    R,
    U,
    W,
    forces_moments,
)
from .mission import RELATIVE_FRAMES, MavCmd, MissionItem
from .modes import FlightMode
from .params import ParamStore
from .rotation import euler_to_quat, quat_to_euler
from .trim import compute_trim
from .turbulence_field import DEFAULT_N_MODES, MIN_N_MODES, TurbulenceField

GUST_MODELS = ("field", "streams")
"""`VehicleConfig.gusts`: one shared `TurbulenceField`, or independent Dryden filter streams."""

FS_CLIMB_DONE_M = 1.5
"""`SimVehicle.guided_lost`: the straight climb ends this close to its height, m."""
FS_CLIMB_MARGIN_S = 10.0
"""... or this long after the climb at CLIMB_RATE_MPS would have reached it, s."""


@dataclass(frozen=True)
class VehicleConfig:
    """Initial conditions and environment of one aircraft (paper Table 4 style).

    Turbulence (when ``turbulence`` is not "none") comes from one of two models, ``gusts``:

    - "field" (default): the shared frozen Dryden field of `turbulence_field`, a function of
      (``seed``, position relative to home, time) only, so every aircraft of a run given the
      same seed, home and ``field_ref_alt_m`` flies through the same air. Its scale length
      is L_u at ``field_ref_alt_m`` m above ground (None: this aircraft's start height, which
      differs between aircraft of a run; give the leader's start height to share the field).
    - "streams": independent Dryden filters per aircraft (`atmosphere.Atmosphere`) seeded by
      ``seed``; give each aircraft its own seed. Stronger on the controller (no correlation
      between neighbours) and with the altitude-dependent L_w of the spec.
    """

    home_lat_deg: float = -35.363262
    home_lon_deg: float = 149.165237
    home_alt_m: float = 0.0
    start_ned_m: tuple[float, float, float] = (0.0, 0.0, -1000.0)
    heading_deg: float = 90.0
    airspeed_mps: float = 20.0
    wind_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence: str = "none"
    shear_exponent: float = 0.0
    shear_ref_alt_m: float = 1000.0
    isa_density: bool = False
    seed: int = 0
    dt_s: float = 0.01
    gusts: str = "field"
    field_ref_alt_m: float | None = None
    field_modes: int = DEFAULT_N_MODES  # Fourier modes of the shared field

    def __post_init__(self) -> None:
        if (
            isinstance(self.field_modes, bool)
            or not isinstance(self.field_modes, int)
            or (self.field_modes < MIN_N_MODES)
        ):
            raise ValueError(
                f"VehicleConfig.field_modes must be an integer >= {MIN_N_MODES}, got "
                f"{self.field_modes!r}"
            )
        if self.gusts not in GUST_MODELS:
            raise ValueError(
                f"VehicleConfig.gusts must be one of {', '.join(GUST_MODELS)}, got {self.gusts!r}"
            )
        ref = self.field_ref_alt_m
        if ref is not None and not (
            isinstance(ref, int | float) and math.isfinite(ref) and ref >= 0.0
        ):
            raise ValueError(
                f"VehicleConfig.field_ref_alt_m must be None or a height >= 0 m above ground, "
                f"got {ref!r}"
            )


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


@functools.lru_cache(maxsize=4)
def _throttle_table(params: AerosondeParams) -> np.ndarray:
    return ap.throttle_table(params)


@dataclass
class _NavTarget:
    """A mission item resolved to local coordinates."""

    n_m: float
    e_m: float
    alt_rel_m: float


@dataclass
class _AutoState:
    leg_start_ne: tuple[float, float] = (0.0, 0.0)
    loiter_angle_rad: float = 0.0
    loiter_last_phi: float | None = None
    loiter_on_circle_since_s: float | None = None
    jump_counts: dict[int, int] = field(default_factory=dict)
    complete: bool = False
    hold_ne_alt: tuple[float, float, float] | None = None


class SimVehicle:
    """One aircraft. All times are simulated seconds; nothing here reads the wall clock."""

    def __init__(
        self,
        config: VehicleConfig,
        params: ParamStore | None = None,
        aero: AerosondeParams = DEFAULT,
    ) -> None:
        self.config = config
        self.params = params if params is not None else ParamStore()
        self.aero = aero
        self.dt_s = config.dt_s
        self.time_s = 0.0
        self.mode = FlightMode.CRUISE
        self.armed = False
        self.counters = _Counters()
        self._events: list[VehicleEvent] = []
        self._mission: list[MissionItem] = []
        self._targets: dict[int, _NavTarget] = {}
        self.mission_current = 0
        self._auto = _AutoState()
        self._target: AttitudeTarget | None = None
        self._guided_since_s = 0.0
        # the guided waypoint (ArduPlane's guided_WP_loc): where GUIDED was entered, or the
        # last DO_REPOSITION; flown to when the setpoints stop with FS_GUIDED_ACT = 1
        self._guided_wp = _NavTarget(0.0, 0.0, 0.0)
        self._guided_wp_dir = 1.0
        self._guided_wp_flying = False
        self._guided_wp_circling = False
        self.airspeed_target_mps = float(config.airspeed_mps)
        self._prm = aero.pack()
        self._geo = GeoOrigin(config.home_lat_deg, config.home_lon_deg, config.home_alt_m)
        self._thr_table = _throttle_table(aero)
        self._gains = ap.gain_vector(self.params)[None, :]  # a fleet of one: (1, G)
        self._params_version = self.params.version
        # per-vehicle arrays, leading dimension 1 (the batch engine uses the same kernels with N)
        trim = compute_trim(config.airspeed_mps, params=aero)
        x = trim.state.copy()
        x[E0 : E3 + 1] = euler_to_quat(0.0, trim.pitch_rad, math.radians(config.heading_deg))
        x[PN], x[PE], x[PD] = config.start_ned_m
        self._x = x[None, :].copy()
        self._act = trim.controls[None, :].copy()
        self._act_cmd = self._act.copy()
        self._ap = np.zeros((1, ap.N_AP))
        self._cmd = np.zeros((1, ap.N_CMD))
        self._path = np.zeros((1, ap.N_PATH))
        self._work = np.zeros((1, 6, N_STATE))
        self._aux = np.zeros((1, N_AUX))
        self._alt_above_ground = np.zeros(1)
        self._airspeed = np.zeros(1)
        self._alt_amsl = np.zeros(1)
        turb = (
            Turbulence(config.turbulence)
            if isinstance(config.turbulence, str)
            else config.turbulence
        )
        self.atmosphere = Atmosphere(
            AtmosphereConfig(
                wind_ned_mps=tuple(config.wind_ned_mps),  # type: ignore[arg-type]
                shear_exponent=config.shear_exponent,
                shear_ref_alt_m=config.shear_ref_alt_m,
                turbulence=turb,
                isa_density=config.isa_density,
            ),
            1,
            np.random.default_rng(config.seed),
            self.dt_s,
        )
        self.turbulence_field: TurbulenceField | None = None
        if turb is not Turbulence.NONE and config.gusts == "field":
            ref = -x[PD] if config.field_ref_alt_m is None else config.field_ref_alt_m
            self.turbulence_field = TurbulenceField(
                turb, config.seed, float(max(ref, 0.0)), config.wind_ned_mps, config.field_modes
            )
        self._wind = self.atmosphere.steady_wind_ned(np.array([-x[PD]]))
        self._gust = np.zeros((1, 3))
        self._rho = self.atmosphere.density(np.array([config.home_alt_m - x[PD]]))
        self._refresh_aux()
        self._hold_course_rad = math.radians(config.heading_deg)
        self._hold_alt_m = -x[PD]
        self._enter_mode(FlightMode.CRUISE)

    # --- commands -------------------------------------------------------------------------
    def arm(self, armed: bool) -> bool:
        if bool(armed) != self.armed:
            self.armed = bool(armed)
            self._emit(EventKind.STATUSTEXT, "Armed" if armed else "Disarmed")
            if not armed and self.mode in (FlightMode.GUIDED, FlightMode.AUTO):
                self._set_mode_internal(FlightMode.CRUISE, "disarmed")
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
            self._set_mode_internal(mode, "")
        return True

    def set_attitude_target(
        self,
        q_body_to_ned: Sequence[float] | None,
        body_rates_radps: Sequence[float] | None,
        thrust: float | None,
    ) -> bool:
        """Accept a SET_ATTITUDE_TARGET (already split by type_mask); False if rejected.

        Accepted in any mode (so a companion may stream before it asks for GUIDED, as PX4
        offboard requires); acted on only in GUIDED.
        """
        vals = [
            *(() if q_body_to_ned is None else q_body_to_ned),
            *(() if body_rates_radps is None else body_rates_radps),
        ]
        if thrust is not None:
            vals.append(thrust)
        if not all(math.isfinite(v) for v in vals) or (
            thrust is not None and not 0.0 <= thrust <= 1.0
        ):
            self.counters.rejected_setpoints += 1
            return False
        q = None
        if q_body_to_ned is not None:
            qa = np.asarray(q_body_to_ned, dtype=float)
            nrm = float(np.linalg.norm(qa))
            if qa.shape != (4,) or not 0.5 < nrm < 1.5:
                self.counters.rejected_setpoints += 1
                return False
            q = qa / nrm
        rates = None
        if body_rates_radps is not None:
            rates = np.asarray(body_rates_radps, dtype=float)
            if rates.shape != (3,) or float(np.max(np.abs(rates))) > 10.0:
                self.counters.rejected_setpoints += 1
                return False
        if q is None and rates is None and thrust is None:
            self.counters.rejected_setpoints += 1
            return False
        self._target = AttitudeTarget(self.time_s, q, rates, thrust)
        return True

    def set_mission(self, items: Sequence[MissionItem]) -> None:
        """Replace the mission (already validated, seq 0 = home). Current resets to 1."""
        self._mission = list(items)
        self._targets = {}
        c = self.config
        for it in self._mission[1:]:
            if it.command in (
                MavCmd.NAV_WAYPOINT,
                MavCmd.NAV_LOITER_UNLIM,
                MavCmd.NAV_LOITER_TURNS,
                MavCmd.NAV_LOITER_TIME,
            ):
                n, e, _ = pymap3d.geodetic2ned(
                    it.lat_deg,
                    it.lon_deg,
                    c.home_alt_m,
                    c.home_lat_deg,
                    c.home_lon_deg,
                    c.home_alt_m,
                )
                alt_rel = it.z if it.frame in RELATIVE_FRAMES else it.z - c.home_alt_m
                self._targets[it.seq] = _NavTarget(float(n), float(e), float(alt_rel))
        self.mission_current = 1 if len(items) > 1 else 0
        self._auto = _AutoState(leg_start_ne=(float(self._x[0, PN]), float(self._x[0, PE])))
        if self.mode == FlightMode.AUTO:
            if len(items) < 2:
                self._set_mode_internal(FlightMode.LOITER, "mission cleared")
            else:
                self._begin_item()
        self._emit(EventKind.MISSION_CURRENT, seq=self.mission_current)

    def mission_items(self) -> list[MissionItem]:
        return list(self._mission)

    def set_mission_current(self, seq: int) -> bool:
        if not 1 <= seq < len(self._mission):
            return False
        self.mission_current = seq
        self._auto = _AutoState(
            leg_start_ne=(float(self._x[0, PN]), float(self._x[0, PE])),
            jump_counts=self._auto.jump_counts,
        )
        if self.mode == FlightMode.AUTO:
            self._begin_item()
        self._emit(EventKind.MISSION_CURRENT, seq=seq)
        return True

    def start_mission(self) -> bool:
        """MAV_CMD_MISSION_START: restart at item 1 and switch to AUTO."""
        if len(self._mission) < 2 or not self.armed:
            return False
        self.mission_current = 1
        self._auto = _AutoState(leg_start_ne=(float(self._x[0, PN]), float(self._x[0, PE])))
        if self.mode == FlightMode.AUTO:
            self._begin_item()
            return True
        return self.set_mode(FlightMode.AUTO)

    def change_speed(self, airspeed_mps: float) -> bool:
        lo, hi = self.params["ARSPD_MIN"], self.params["ARSPD_MAX"]
        if not (math.isfinite(airspeed_mps) and lo <= airspeed_mps <= hi):
            return False
        self.airspeed_target_mps = float(airspeed_mps)
        return True

    def return_to_launch(self) -> bool:
        return self.set_mode(FlightMode.RTL)

    def drain_events(self) -> list[VehicleEvent]:
        ev, self._events = self._events, []
        return ev

    # --- simulation -----------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        """Advance n steps of dt_s: mode logic, atmosphere, autopilot, actuators, RK4."""
        for _ in range(n):
            if self.params.version != self._params_version:
                self._gains = ap.gain_vector(self.params)[None, :]  # a fleet of one: (1, G)
                self._params_version = self.params.version
            self._mode_logic()
            x = self._x[0]
            if self.atmosphere._level or self.config.shear_exponent or self.config.isa_density:
                self._alt_above_ground[0] = -x[PD]
                self._airspeed[0] = self._aux[0, AUX_VA]
                self._alt_amsl[0] = self.config.home_alt_m - x[PD]
                self._wind = self.atmosphere.steady_wind_ned(self._alt_above_ground)
                if self.turbulence_field is not None:
                    g = self.turbulence_field.gust_ned(x[PN : PD + 1], -x[PD], self.time_s)
                    _ned_to_body_into(x[E0 : E3 + 1], g, self._gust[0])
                else:
                    self._gust = self.atmosphere.step_gusts(self._alt_above_ground, self._airspeed)
                self._rho = self.atmosphere.density(self._alt_amsl)
            ap.fleet_step(
                self._x,
                self._act,
                self._ap,
                self._cmd,
                self._path,
                self._gains,
                self._thr_table,
                self._prm,
                self._wind,
                self._gust,
                self._rho,
                self.dt_s,
                self._work,
                self._aux,
                self._act_cmd,
            )
            self.time_s += self.dt_s

    def snapshot(self) -> VehicleSnapshot:
        x = self._x[0]
        aux = self._aux[0]
        roll, pitch, yaw = quat_to_euler(x[E0], x[E0 + 1], x[E0 + 2], x[E3])
        q = x[E0 : E3 + 1].copy()
        vel = _body_to_ned(q, x[U : W + 1])
        lat, lon, alt = self._geo.point_to_geodetic(float(x[PN]), float(x[PE]), float(x[PD]))
        gs = math.hypot(vel[0], vel[1])
        return VehicleSnapshot(
            time_s=self.time_s,
            pos_ned_m=x[PN : PD + 1].copy(),
            vel_ned_mps=vel,
            q_body_to_ned=q,
            roll_rad=roll,
            pitch_rad=pitch,
            yaw_rad=yaw,
            omega_body_radps=x[P : R + 1].copy(),
            accel_body_mps2=np.array([aux[AUX_AX], aux[AUX_AY], aux[AUX_AZ]]),
            airspeed_mps=float(aux[AUX_VA]),
            groundspeed_mps=gs,
            course_rad=math.atan2(vel[1], vel[0]) if gs > 0.1 else yaw,
            alpha_rad=float(aux[AUX_ALPHA]),
            beta_rad=float(aux[AUX_BETA]),
            lat_deg=float(lat),
            lon_deg=float(lon),
            alt_amsl_m=float(alt),
            alt_rel_m=float(-x[PD]),
            climb_mps=float(-vel[2]),
            throttle=float(self._act[0, 3]),
            elevator_rad=float(self._act[0, 0]),
            aileron_rad=float(self._act[0, 1]),
            rudder_rad=float(self._act[0, 2]),
            wind_ned_mps=np.asarray(self._wind[0], dtype=float).copy(),
        )

    @property
    def gust_body_mps(self) -> np.ndarray:
        """The gust of the last step along body x, y, z, m/s (a copy; zeros before any step)."""
        return np.asarray(self._gust[0], dtype=float).copy()

    @property
    def course_command_rad(self) -> float:
        """The navigation loop's last course command (for tests and telemetry)."""
        return float(self._ap[0, ap.S_COURSE_CMD])

    # --- mode logic -----------------------------------------------------------------------
    def _set_mode_internal(self, mode: FlightMode, why: str, severity: int = 6) -> None:
        self.mode = mode
        self._enter_mode(mode)
        self._emit(EventKind.MODE_CHANGED, mode.name)
        text = f"Mode {mode.name}" + (f": {why}" if why else "")
        self._emit(EventKind.STATUSTEXT, text, severity=severity)

    def _enter_mode(self, mode: FlightMode) -> None:
        x = self._x[0]
        self._fs_climb_until_s = math.nan  # no failsafe climb under way (`guided_lost`)
        self._hold_alt_m = float(-x[PD])
        vel = _body_to_ned(x[E0 : E3 + 1], x[U : W + 1])
        self._hold_course_rad = math.atan2(vel[1], vel[0])
        cmd = self._cmd[0]
        path = self._path[0]
        cmd[ap.C_KIND] = ap.KIND_NAV
        cmd[ap.C_COURSE] = self._hold_course_rad
        cmd[ap.C_ALT] = self._hold_alt_m
        cmd[ap.C_AIRSPEED] = self.airspeed_target_mps
        cmd[ap.C_BANK_LIMIT] = math.radians(self.params["NAV_ROLL_DEG"])
        cmd[ap.C_RATE_MODE] = 0.0
        path[:] = 0.0
        if mode == FlightMode.LOITER:
            self._set_orbit(float(x[PN]), float(x[PE]), self.params["WP_LOITER_RAD"], 1.0)
        elif mode == FlightMode.RTL:
            self._set_orbit(0.0, 0.0, self.params["WP_LOITER_RAD"], 1.0)
        elif mode == FlightMode.GUIDED:
            self._guided_since_s = self.time_s
            self._guided_wp = _NavTarget(float(x[PN]), float(x[PE]), float(-x[PD]))
            self._guided_wp_dir = 1.0
            self._guided_wp_flying = False
        elif mode == FlightMode.AUTO:
            if self.mission_current < 1:
                self.mission_current = 1
            self._auto = _AutoState(
                leg_start_ne=(float(x[PN]), float(x[PE])), jump_counts=self._auto.jump_counts
            )
            self._begin_item()

    def _set_orbit(self, n: float, e: float, radius_m: float, direction: float) -> None:
        path = self._path[0]
        path[ap.PA_KIND] = ap.PATH_ORBIT
        path[ap.PA_N] = n
        path[ap.PA_E] = e
        path[ap.PA_RHO] = radius_m
        path[ap.PA_DIR] = direction

    def _mode_logic(self) -> None:
        cmd = self._cmd[0]
        cmd[ap.C_AIRSPEED] = self.airspeed_target_mps
        if self.mode == FlightMode.GUIDED:
            self._guided_logic(cmd)
        elif self.mode == FlightMode.AUTO:
            self._auto_logic()
        elif self.mode == FlightMode.LOITER and not math.isnan(self._fs_climb_until_s):
            self._failsafe_climb_logic()

    def guided_lost(self) -> None:
        """The GUIDED setpoint stream stopped for GUIDED_TIMEOUT_S: LOITER where the aircraft
        is. With FS_GUIDED_ALT_M set (a swarm gives each follower its own), the LOITER first
        climbs that far straight on, along the course and at the airspeed it had, and only
        then circles, round the point where the climb ended: a circle begun at once would
        sweep across the paths of the UAVs behind it before it was clear of their height,
        while straight on it flies parallel to them."""
        self._set_mode_internal(FlightMode.LOITER, "GUIDED setpoints lost", severity=4)
        raise_m = self.params["FS_GUIDED_ALT_M"]
        if raise_m > 0.0 and self.mode == FlightMode.LOITER:
            self._hold_alt_m += raise_m
            self._cmd[0][ap.C_ALT] = self._hold_alt_m
            self._path[0][:] = 0.0  # course hold (set on entry) until the climb is done
            climb_s = raise_m / self.params["CLIMB_RATE_MPS"]
            self._fs_climb_until_s = self.time_s + climb_s + FS_CLIMB_MARGIN_S
            self._emit(
                EventKind.STATUSTEXT,
                f"Failsafe: climbing {raise_m:.0f} m straight on before loitering",
                severity=4,
            )

    def _failsafe_climb_logic(self) -> None:
        """End the straight climb of `guided_lost` when the height is reached (within
        FS_CLIMB_DONE_M) or its time is up: the circle begins where the aircraft is."""
        x = self._x[0]
        done = abs(-float(x[PD]) - self._hold_alt_m) <= FS_CLIMB_DONE_M
        if done or self.time_s >= self._fs_climb_until_s:
            self._fs_climb_until_s = math.nan
            self._set_orbit(float(x[PN]), float(x[PE]), self.params["WP_LOITER_RAD"], 1.0)

    def reposition(self, lat_deg: float, lon_deg: float, alt_rel_m: float, ccw: bool) -> bool:
        """MAV_CMD_DO_REPOSITION in GUIDED: move the guided waypoint (False in any other mode,
        as ArduPlane answers FAILED). Flown to only while no attitude setpoint holds
        (`FS_GUIDED_ACT` = 1); the loiter there turns counter-clockwise if ``ccw``."""
        if self.mode != FlightMode.GUIDED:
            return False
        n, e, _ = self._geo.point_to_ned(lat_deg, lon_deg, self.config.home_alt_m)
        self._guided_wp = _NavTarget(n, e, float(alt_rel_m))
        self._guided_wp_dir = -1.0 if ccw else 1.0
        self._guided_wp_circling = False
        return True

    @property
    def guided_waypoint_ned(self) -> tuple[float, float, float]:
        """The guided waypoint in local NED, m (down positive)."""
        wp = self._guided_wp
        return (wp.n_m, wp.e_m, -wp.alt_rel_m)

    def _fly_to_guided_wp(self, cmd: np.ndarray) -> None:
        """ArduPlane's GUIDED without an attitude override: head straight for the guided
        waypoint (no cross-track: `set_guided_WP` turns it off), and from two loiter radii
        off it, loiter round it at WP_LOITER_RAD."""
        if not self._guided_wp_flying:
            self._guided_wp_flying = True
            self._guided_wp_circling = False
            if self._target is not None:
                self._emit(
                    EventKind.STATUSTEXT,
                    "GUIDED setpoints lost: flying to the guided waypoint",
                    severity=4,
                )
        wp = self._guided_wp
        cmd[ap.C_KIND] = ap.KIND_NAV
        cmd[ap.C_ALT] = wp.alt_rel_m
        cmd[ap.C_BANK_LIMIT] = math.radians(self.params["NAV_ROLL_DEG"])
        cmd[ap.C_RATE_MODE] = 0.0
        x = self._x[0]
        dn, de = wp.n_m - float(x[PN]), wp.e_m - float(x[PE])
        dist, rho = math.hypot(dn, de), self.params["WP_LOITER_RAD"]
        if not self._guided_wp_circling and dist > 2.0 * rho:
            path = self._path[0]  # a line from here through the point: straight at it
            path[:] = 0.0
            path[ap.PA_KIND] = ap.PATH_LINE
            path[ap.PA_N], path[ap.PA_E] = float(x[PN]), float(x[PE])
            path[ap.PA_QN], path[ap.PA_QE] = dn / dist, de / dist
            return
        self._guided_wp_circling = True
        self._set_orbit(wp.n_m, wp.e_m, rho, self._guided_wp_dir)

    def _guided_logic(self, cmd: np.ndarray) -> None:
        t = self._target
        if self.params["FS_GUIDED_ACT"] >= 0.5:  # as ArduPlane: no setpoint, the guided WP
            if t is None or self.time_s - t.time_s > self.params["GUIDED_TIMEOUT_S"]:
                self._fly_to_guided_wp(cmd)
                return
            self._guided_wp_flying = False
            self._attitude_command(cmd, t)
            return
        last = max(self._guided_since_s, t.time_s if t is not None else -math.inf)
        if self.time_s - last > self.params["GUIDED_TIMEOUT_S"]:
            self.guided_lost()
            return
        if t is None or self.time_s - t.time_s > self.params["GUIDED_TIMEOUT_S"]:
            return  # no fresh setpoint yet: hold course and altitude (set on entry)
        self._attitude_command(cmd, t)

    def _attitude_command(self, cmd: np.ndarray, t: AttitudeTarget) -> None:
        cmd[ap.C_KIND] = ap.KIND_ATTITUDE
        cmd[ap.C_BANK_LIMIT] = math.radians(self.params["LIM_ROLL_DEG"])
        if t.q_body_to_ned is not None:
            roll, pitch, _ = quat_to_euler(*t.q_body_to_ned)
            cmd[ap.C_ROLL] = roll
            cmd[ap.C_PITCH] = pitch
            cmd[ap.C_RATE_MODE] = 0.0
        else:
            cmd[ap.C_RATE_MODE] = 1.0
        if t.body_rates_radps is not None:
            cmd[ap.C_ROLL_RATE] = t.body_rates_radps[0]
            cmd[ap.C_PITCH_RATE] = t.body_rates_radps[1]
        else:
            cmd[ap.C_ROLL_RATE] = 0.0
            cmd[ap.C_PITCH_RATE] = 0.0
        cmd[ap.C_THRUST] = -1.0 if t.thrust is None else t.thrust

    # --- AUTO: mission sequencing ------------------------------------------------------
    def _begin_item(self) -> None:
        """Set up the loops for the current item, executing DO_ items on the way."""
        guard = 0
        while self.mission_current < len(self._mission) and guard < 1000:
            guard += 1
            it = self._mission[self.mission_current]
            if it.command == MavCmd.DO_CHANGE_SPEED:
                if it.param2 > 0:
                    self.change_speed(it.param2)
                self._item_done(it.seq)
                continue
            if it.command == MavCmd.DO_JUMP:
                target, repeat = int(it.param1), int(it.param2)
                done = self._auto.jump_counts.get(it.seq, 0)
                if repeat < 0 or done < repeat:
                    self._auto.jump_counts[it.seq] = done + 1
                    self.mission_current = target
                    self._emit(EventKind.MISSION_CURRENT, seq=target)
                else:
                    self._item_done(it.seq)
                continue
            if it.command == MavCmd.NAV_RETURN_TO_LAUNCH:
                self._item_done(it.seq, advance=False)
                self._set_mode_internal(FlightMode.RTL, "mission RTL")
                return
            if it.seq not in self._targets:
                self._item_done(it.seq)
                continue
            self._setup_nav(it)
            return
        self._mission_complete()

    def _setup_nav(self, it: MissionItem) -> None:
        tgt = self._targets[it.seq]
        cmd = self._cmd[0]
        path = self._path[0]
        cmd[ap.C_KIND] = ap.KIND_NAV
        cmd[ap.C_ALT] = tgt.alt_rel_m
        cmd[ap.C_BANK_LIMIT] = math.radians(self.params["NAV_ROLL_DEG"])
        self._auto.loiter_angle_rad = 0.0
        self._auto.loiter_last_phi = None
        self._auto.loiter_on_circle_since_s = None
        if it.command == MavCmd.NAV_WAYPOINT:
            a_n, a_e = self._auto.leg_start_ne
            dn, de = tgt.n_m - a_n, tgt.e_m - a_e
            dist = math.hypot(dn, de)
            path[:] = 0.0
            if dist < 1.0:
                x = self._x[0]
                dn, de = tgt.n_m - x[PN], tgt.e_m - x[PE]
                dist = max(math.hypot(dn, de), 1e-6)
                a_n, a_e = float(x[PN]), float(x[PE])
            path[ap.PA_KIND] = ap.PATH_LINE
            path[ap.PA_N], path[ap.PA_E] = a_n, a_e
            path[ap.PA_QN], path[ap.PA_QE] = dn / dist, de / dist
        else:
            radius = abs(it.param3) if it.param3 != 0 else self.params["WP_LOITER_RAD"]
            direction = -1.0 if it.param3 < 0 else 1.0
            self._set_orbit(tgt.n_m, tgt.e_m, radius, direction)

    def _auto_logic(self) -> None:
        if self._auto.complete or self.mission_current >= len(self._mission):
            return
        it = self._mission[self.mission_current]
        tgt = self._targets.get(it.seq)
        if tgt is None:
            return
        x = self._x[0]
        pn, pe = float(x[PN]), float(x[PE])
        if it.command == MavCmd.NAV_WAYPOINT:
            radius = it.param2 if it.param2 > 0 else self.params["WP_RADIUS_M"]
            dn, de = pn - tgt.n_m, pe - tgt.e_m
            path = self._path[0]
            passed = dn * path[ap.PA_QN] + de * path[ap.PA_QE] > 0.0
            if math.hypot(dn, de) <= radius or passed:
                self._auto.leg_start_ne = (tgt.n_m, tgt.e_m)
                self._item_done(it.seq)
                self._begin_item()
            return
        if it.command == MavCmd.NAV_LOITER_UNLIM:
            return
        path = self._path[0]
        rho = path[ap.PA_RHO]
        dn, de = pn - tgt.n_m, pe - tgt.e_m
        d = math.hypot(dn, de)
        on_circle = abs(d - rho) < max(0.25 * rho, 20.0)
        if not on_circle and self._auto.loiter_last_phi is None:
            return
        phi = math.atan2(de, dn)
        if self._auto.loiter_last_phi is None:
            self._auto.loiter_last_phi = phi
            self._auto.loiter_on_circle_since_s = self.time_s
            return
        dphi = (phi - self._auto.loiter_last_phi + math.pi) % (2 * math.pi) - math.pi
        self._auto.loiter_last_phi = phi
        self._auto.loiter_angle_rad += dphi * path[ap.PA_DIR]
        since = self._auto.loiter_on_circle_since_s or self.time_s
        if it.command == MavCmd.NAV_LOITER_TURNS:
            done = self._auto.loiter_angle_rad >= 2 * math.pi * it.param1
        else:  # NAV_LOITER_TIME
            done = self.time_s - since >= it.param1
        if done:
            self._auto.leg_start_ne = (pn, pe)
            self._item_done(it.seq)
            self._begin_item()

    def _item_done(self, seq: int, advance: bool = True) -> None:
        self._emit(EventKind.ITEM_REACHED, seq=seq)
        if advance:
            self.mission_current = seq + 1
            if self.mission_current < len(self._mission):
                self._emit(EventKind.MISSION_CURRENT, seq=self.mission_current)

    def _mission_complete(self) -> None:
        self._auto.complete = True
        self.mission_current = max(1, len(self._mission) - 1)
        x = self._x[0]
        last = next((self._targets[s] for s in sorted(self._targets, reverse=True)), None)
        n, e = (last.n_m, last.e_m) if last is not None else (float(x[PN]), float(x[PE]))
        self._set_orbit(n, e, self.params["WP_LOITER_RAD"], 1.0)
        self._emit(EventKind.STATUSTEXT, "Mission complete: loitering at the last waypoint")

    def _refresh_aux(self) -> None:
        fm = np.zeros(6)
        forces_moments(
            self._x[0],
            self._act[0],
            self._wind[0],
            self._gust[0],
            float(self._rho[0]),
            self._prm,
            fm,
            self._aux[0],
        )

    def _emit(self, kind: EventKind, text: str = "", seq: int = -1, severity: int = 6) -> None:
        self._events.append(VehicleEvent(kind, self.time_s, text, seq, severity))


def _body_to_ned(q: np.ndarray, v_body: np.ndarray) -> np.ndarray:
    e0, e1, e2, e3 = (float(c) for c in q)
    u, v, w = (float(c) for c in v_body)
    return np.array(
        [
            (e1 * e1 + e0 * e0 - e2 * e2 - e3 * e3) * u
            + 2 * (e1 * e2 - e3 * e0) * v
            + 2 * (e1 * e3 + e2 * e0) * w,
            2 * (e1 * e2 + e3 * e0) * u
            + (e2 * e2 + e0 * e0 - e1 * e1 - e3 * e3) * v
            + 2 * (e2 * e3 - e1 * e0) * w,
            2 * (e1 * e3 - e2 * e0) * u
            + 2 * (e2 * e3 + e1 * e0) * v
            + (e3 * e3 + e0 * e0 - e1 * e1 - e2 * e2) * w,
        ]
    )


def _ned_to_body_into(q: np.ndarray, v_ned: np.ndarray, out: np.ndarray) -> None:
    """out = Rᵀ v_ned, R the body-to-NED rotation of q (the transpose of `_body_to_ned`)."""
    e0, e1, e2, e3 = (float(c) for c in q)
    n, e, d = (float(c) for c in v_ned)
    out[0] = (
        (e1 * e1 + e0 * e0 - e2 * e2 - e3 * e3) * n
        + 2 * (e1 * e2 + e3 * e0) * e
        + 2 * (e1 * e3 - e2 * e0) * d
    )
    out[1] = (
        2 * (e1 * e2 - e3 * e0) * n
        + (e2 * e2 + e0 * e0 - e1 * e1 - e3 * e3) * e
        + 2 * (e2 * e3 + e1 * e0) * d
    )
    out[2] = (
        2 * (e1 * e3 + e2 * e0) * n
        + 2 * (e2 * e3 - e1 * e0) * e
        + (e3 * e3 + e0 * e0 - e1 * e1 - e2 * e2) * d
    )
