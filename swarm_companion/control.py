"""Guidance acceleration -> attitude and thrust setpoint, as SET_ATTITUDE_TARGET carries it.

The lower half of the paper's guidance-control chain (Haghighi et al. 2019, Eq. 16 and Fig. 6):
the commanded NED acceleration from `swarm_companion.guidance` becomes a bank angle (the
horizontal lateral component, coordinated turn ``tan φ = a_lat / g``, plus feed-forward of the
frontal UAV's turn rate), a pitch angle (the vertical component, as a flight-path-angle
change) and a thrust from the commanded airspeed (a PI over airspeed error around the
Aerosonde's trim throttle), or the airspeed itself for an autopilot that runs its own speed
loop. Bank, pitch and thrust are limited in value and rate; the rate limiter's memory is an
explicit `ControlState`.

Units and frames: NED accelerations in m/s², angles in radians (3-2-1 Euler, see
`swarm_companion.frames`), ``q_body_to_ned`` scalar first, thrust 0..1. One vehicle or a batch
(leading axes); pure functions, no I/O, no clock. One unbatched vehicle takes a scalar path
in `SetpointController.step` (the same equations with the `math` module, equal to round-off;
see ``tests/test_hotpath.py``), because numpy's overhead on single values dominated the
daemon's per-setpoint time.
"""

from __future__ import annotations

import enum
import itertools
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from swarm_companion.frames import FloatArray, euler_to_quat, euler_to_unit_quat
from swarm_companion.kinematics import KinematicState, ScalarKinematics, Vec3

__all__ = [
    "ALPHA_MAX_RAD",
    "ALPHA_MIN_RAD",
    "TRIM_THROTTLE_TABLE",
    "AttitudeSetpoint",
    "ControlLimits",
    "ControlState",
    "ScalarControlState",
    "ScalarSetpoint",
    "SetpointController",
    "ThrottleGains",
    "ThrustMode",
    "bank_from_lateral_accel",
    "body_rates_from_euler_rates",
    "flight_path_angle_rad",
    "pitch_from_vertical_accel",
    "rate_limit",
    "trim_throttle",
]

G_MPS2 = 9.81
"""Gravity, m/s² (Beard & McLain's Aerosonde parameter set, docs/aerosonde.md)."""

TRIM_THROTTLE_TABLE: tuple[tuple[float, float], ...] = (
    (20.0, 0.555),
    (25.0, 0.6768),
    (36.0, 0.965),
)
"""Level-flight trim throttle (airspeed m/s, throttle 0..1) of the Aerosonde model.

Source: Beard & McLain, *Small Unmanned Aircraft*, book code ``mavsim_public`` chapter 5 trim
(0.6768 at 25 m/s) and the same model trimmed at 20 and 36 m/s, as collected in
``docs/aerosonde.md``. Interpolated linearly, held constant outside the table.
"""

_EPS_SPEED_MPS = 1e-6


class ThrustMode(enum.Enum):
    """Who closes the airspeed loop.

    ``THROTTLE``: the companion runs a PI from airspeed error to throttle and sends thrust
    (what SET_ATTITUDE_TARGET's thrust field carries to ArduPlane/PX4).
    ``AIRSPEED``: the autopilot runs its own speed loop (TECS); the setpoint's thrust is None,
    which the daemon sends as type_mask bit 64, "ignore thrust": the autopilot holds its target
    airspeed. ``airspeed_cmd_mps`` is still computed, but the daemon does not send it, so in
    this mode the along-track gap is not closed.
    """

    THROTTLE = "throttle"
    AIRSPEED = "airspeed"


@dataclass(frozen=True)
class ControlLimits:
    """Setpoint limits. Angles in rad, rates in rad/s, thrust 0..1 and 1/s.

    Defaults: bank ±35° (the point-mass study of docs/guidance.md; inside ArduPlane's 45° ROLL_LIMIT
    and the sim autopilot's LIM_ROLL_DEG 45), bank rate 45°/s, pitch −25°..+25° (the sim
    autopilot's LIM_PITCH_MIN/MAX; a follower needs the pitch its frontal UAV's autopilot may
    use: in the 4–6 m/s vertical gusts of moderate turbulence the leader held its height at
    +25° while followers capped at 20° sank 20–28 m below their slots), pitch rate 15°/s,
    thrust 0..1 at up to 2 per second. On a real autopilot keep them inside its own pitch
    limits (ArduPlane PTCH_LIM_MAX_DEG / PTCH_LIM_MIN_DEG, PX4 FW_P_LIM_MAX / FW_P_LIM_MIN).
    """

    bank_max_rad: float = math.radians(35.0)
    bank_rate_max_radps: float = math.radians(45.0)
    pitch_min_rad: float = math.radians(-25.0)
    pitch_max_rad: float = math.radians(25.0)
    pitch_rate_max_radps: float = math.radians(15.0)
    thrust_min: float = 0.0
    thrust_max: float = 1.0
    thrust_rate_max_per_s: float = 2.0

    def __post_init__(self) -> None:
        if not 0.0 < self.bank_max_rad < math.pi / 2:
            raise ValueError(
                f"ControlLimits.bank_max_rad must be in (0, pi/2), got {self.bank_max_rad}"
            )
        if not -math.pi / 2 < self.pitch_min_rad < self.pitch_max_rad < math.pi / 2:
            raise ValueError("ControlLimits: need -pi/2 < pitch_min_rad < pitch_max_rad < pi/2")
        if not 0.0 <= self.thrust_min < self.thrust_max <= 1.0:
            raise ValueError("ControlLimits: need 0 <= thrust_min < thrust_max <= 1")
        for name in ("bank_rate_max_radps", "pitch_rate_max_radps", "thrust_rate_max_per_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"ControlLimits.{name} must be > 0")


@dataclass(frozen=True)
class ThrottleGains:
    """Airspeed -> throttle PI, its energy terms, and the pitch-channel horizon.

    ``kp_per_mps`` throttle per m/s of airspeed error (default 0.8, about the sim autopilot's
    own THR_KP: 1 m/s short → +0.8, so the airspeed follows the command within about 0.3 s
    until the throttle saturates), ``ki_per_m`` throttle per m of integrated error (0.3),
    integral limited so it alone never moves throttle by more than ``integral_authority``
    (0.3). The follower's along-track error is a ground-speed error: a soft airspeed loop
    (0.1 throttle per m/s, this project's first default) let it lag its frontal UAV's gust
    response by seconds, metres of along-track error in light turbulence.

    ``climb_ff_per_rad`` (2.2): throttle per radian of commanded flight-path angle, the
    weight's share of the thrust, ``m·g/(∂T/∂δ)`` for the Aerosonde (13.5 kg, about 60 N per
    unit throttle at 20 m/s): a commanded climb gets its thrust at once instead of after the
    airspeed has dropped.

    ``energy_trade_rad_per_mps`` (0.05 rad, 2.9° per m/s), ``energy_trade_margin_mps``
    (0.5) and ``energy_trade_max_rad`` (0.15, 8.6°): when the throttle is at its minimum and
    the aircraft is still faster than commanded by more than the margin (an updraft, or a
    follower that overshot its slot), the pitch rises by this much per m/s of the excess, at
    most the maximum: thrust can take no more energy out, so height takes it, and the
    guidance brings the height back when the speed is down (the way TECS gives speed priority
    when the throttle saturates). Unbounded, it pitched a follower 20° up in moderate
    turbulence.

    ``speed_priority_ahead_m`` (10 m): speed priority for a follower that has overshot. While
    it trades (throttle at its minimum, too fast) *and* is more than this far ahead of its
    slot along the track (``along_error_m``, given by the guidance, low-passed with the time
    constant ``speed_priority_tau_s``, 1 s, below −10 m), the guidance's call to descend
    toward a slot below it is dropped: diving turns height into
    the speed that carries it farther ahead, and at idle nothing takes that speed out again.
    It holds or gains height instead and sheds the speed. Nearer the slot height keeps its
    priority (tried from the slot on, it shook the light-turbulence V: slot rms 0.89 → 1.12 m
    in `v5_straight_east_light`). The filter keeps noise on the measured slot from firing it:
    unfiltered, 30 % noise on the frontal UAV's measured position (12.7 m) raised the slot rms
    of `swarm-sim sensitivity` from 5.5 to 7.9 m (pure pursuit). ``inf`` turns it off; a file
    (`[guidance.throttle]`, finite numbers only) turns it off with a distance no slot error
    reaches, such as 1e6.

    ``flight_path_tau_s``: the pitch loop's time constant used to turn a vertical acceleration
    into a flight-path change, ``Δγ = a_up·τ/V`` (default 1 s).

    ``alpha_filter_tau_s`` (default 0: off): the measured pitch minus flight path that the pitch
    command adds, low-passed with this time constant before its range is applied. Unfiltered,
    the pitch command is the commanded flight path plus the pitch minus the flight path now:
    the pitch moves until the flight path is the one commanded, an integral action that the
    flight path's lag behind the pitch makes oscillate (in moderate turbulence the followers'
    climb rate varies twice as much as the leader's between 0.5 and 1 Hz). Filtered, the
    command is proportional above ``1/τ`` and integral below it. With 0.5 s the five moderate
    maneuvers (seeds 1-6, 330 s, `swarm-sim batch`) held 5 % closer on the mean, the same
    flights meeting their floors; in light turbulence they held 0.01-0.03 m wider, so it is off
    by default. ``g_mps2`` gravity.
    """

    kp_per_mps: float = 0.8
    ki_per_m: float = 0.3
    integral_authority: float = 0.3
    climb_ff_per_rad: float = 2.2
    energy_trade_rad_per_mps: float = 0.05
    energy_trade_margin_mps: float = 0.5
    energy_trade_max_rad: float = 0.15
    speed_priority_ahead_m: float = 10.0
    speed_priority_tau_s: float = 1.0
    flight_path_tau_s: float = 1.0
    alpha_filter_tau_s: float = 0.0
    g_mps2: float = G_MPS2

    def __post_init__(self) -> None:
        if not self.speed_priority_ahead_m >= 0.0:  # NaN fails too
            raise ValueError(
                "ThrottleGains.speed_priority_ahead_m must be >= 0 (inf: off), got "
                f"{self.speed_priority_ahead_m}"
            )
        if not (math.isfinite(self.alpha_filter_tau_s) and self.alpha_filter_tau_s >= 0.0):
            raise ValueError(
                "ThrottleGains.alpha_filter_tau_s must be finite and >= 0 (0: off), got "
                f"{self.alpha_filter_tau_s}"
            )
        if not (math.isfinite(self.speed_priority_tau_s) and self.speed_priority_tau_s > 0.0):
            raise ValueError(
                "ThrottleGains.speed_priority_tau_s must be finite and > 0, got "
                f"{self.speed_priority_tau_s}"
            )


def trim_throttle(airspeed_mps: ArrayLike) -> FloatArray:
    """Level-flight trim throttle 0..1 at ``airspeed_mps`` from `TRIM_THROTTLE_TABLE`."""
    v = np.asarray(airspeed_mps, dtype=np.float64)
    xs = np.array([p[0] for p in TRIM_THROTTLE_TABLE])
    ys = np.array([p[1] for p in TRIM_THROTTLE_TABLE])
    return np.asarray(np.interp(v, xs, ys), dtype=np.float64)


def rate_limit(
    previous: ArrayLike, target: ArrayLike, rate_max_per_s: float, dt_s: float
) -> FloatArray:
    """Move from ``previous`` toward ``target`` by at most ``rate_max_per_s · dt_s``."""
    prev = np.asarray(previous, dtype=np.float64)
    step = rate_max_per_s * dt_s
    return np.asarray(prev + np.clip(np.asarray(target) - prev, -step, step), dtype=np.float64)


def _horizontal_right(vel_ned_mps: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Unit right-hand horizontal normal of the ground track and the horizontal speed."""
    v_h = np.hypot(vel_ned_mps[..., 0], vel_ned_mps[..., 1])
    safe = np.where(v_h > _EPS_SPEED_MPS, v_h, 1.0)
    # right = down × v_hat = (-v_e, v_n, 0)/|v_h|; north-east-up fallback: east when not moving.
    right = np.stack(
        [-vel_ned_mps[..., 1] / safe, vel_ned_mps[..., 0] / safe, np.zeros_like(v_h)], axis=-1
    )
    east = np.array([0.0, 1.0, 0.0])
    right = np.where((v_h > _EPS_SPEED_MPS)[..., None], right, east)
    return np.asarray(right, dtype=np.float64), np.asarray(v_h, dtype=np.float64)


def bank_from_lateral_accel(
    accel_ned_mps2: ArrayLike,
    vel_ned_mps: ArrayLike,
    turn_rate_ff_radps: ArrayLike = 0.0,
    g_mps2: float = G_MPS2,
) -> FloatArray:
    """Coordinated-turn bank angle (rad, + right wing down) for a horizontal lateral accel.

    ``a_lat`` is the acceleration's component along the right-hand horizontal normal of the
    ground track; the feed-forward turn rate (rad/s, + turning right, e.g. the frontal UAV's
    yaw rate) adds the centripetal ``V_h·ψ̇``; ``φ = atan((a_lat + V_h·ψ̇)/g)``. Unlimited;
    `SetpointController` applies the limits. ``a_lat = g`` gives 45°.
    """
    accel = np.asarray(accel_ned_mps2, dtype=np.float64)
    vel = np.asarray(vel_ned_mps, dtype=np.float64)
    right, v_h = _horizontal_right(vel)
    a_lat = np.sum(accel * right, axis=-1) + v_h * np.asarray(turn_rate_ff_radps)
    return np.asarray(np.arctan2(a_lat, g_mps2), dtype=np.float64)


def flight_path_angle_rad(vel_ned_mps: ArrayLike) -> FloatArray:
    """Flight-path angle γ (rad, + climbing) of a NED velocity; 0 when not moving."""
    vel = np.asarray(vel_ned_mps, dtype=np.float64)
    v_h = np.hypot(vel[..., 0], vel[..., 1])
    return np.asarray(np.arctan2(-vel[..., 2], v_h), dtype=np.float64)


def pitch_from_vertical_accel(
    accel_ned_mps2: ArrayLike,
    vel_ned_mps: ArrayLike,
    gamma_ref_rad: ArrayLike,
    alpha_rad: ArrayLike,
    flight_path_tau_s: float = 1.0,
) -> FloatArray:
    """Pitch angle (rad, + nose up) that produces the commanded vertical acceleration.

    ``θ = γ_ref + α + a_up·τ/V``: the reference flight path (e.g. the frontal UAV's), plus the
    angle of attack the aircraft is flying at (pitch minus flight path, measured), plus the
    flight-path change a vertical acceleration ``a_up = −a_d`` gives over the pitch loop's
    time constant τ at speed V. Zero speed gives no acceleration term. Unlimited.
    """
    accel = np.asarray(accel_ned_mps2, dtype=np.float64)
    vel = np.asarray(vel_ned_mps, dtype=np.float64)
    speed = np.linalg.norm(vel, axis=-1)
    a_up = -accel[..., 2]
    dgamma = np.where(
        speed > _EPS_SPEED_MPS,
        a_up * flight_path_tau_s / np.where(speed > _EPS_SPEED_MPS, speed, 1.0),
        0.0,
    )
    return np.asarray(np.asarray(gamma_ref_rad) + np.asarray(alpha_rad) + dgamma, dtype=np.float64)


def body_rates_from_euler_rates(
    roll_rad: ArrayLike, pitch_rad: ArrayLike, euler_rate_radps: ArrayLike
) -> FloatArray:
    """Body rates ``[p, q, r]`` (..., 3) rad/s for 3-2-1 Euler rates; inverse of Eq. 17–19."""
    rates = np.asarray(euler_rate_radps, dtype=np.float64)
    phi = np.asarray(roll_rad, dtype=np.float64)
    theta = np.asarray(pitch_rad, dtype=np.float64)
    dphi, dtheta, dpsi = rates[..., 0], rates[..., 1], rates[..., 2]
    sf, cf, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
    p = dphi - dpsi * st
    q = dtheta * cf + dpsi * sf * ct
    r = -dtheta * sf + dpsi * cf * ct
    return np.stack(np.broadcast_arrays(p, q, r), axis=-1)


@dataclass(frozen=True)
class AttitudeSetpoint:
    """What SET_ATTITUDE_TARGET carries, for one vehicle or a batch.

    ``q_body_to_ned`` (..., 4) from ``roll_rad``, ``pitch_rad``, ``yaw_rad`` (3-2-1; yaw is the
    current heading: fixed-wing autopilots fly coordinated turns and ignore it);
    ``thrust`` (...) 0..1 or None (autopilot's own speed loop); ``body_rates_radps`` (..., 3)
    ``[p, q, r]`` or None; ``airspeed_cmd_mps`` (...) the commanded airspeed in either mode.
    """

    q_body_to_ned: FloatArray
    roll_rad: FloatArray
    pitch_rad: FloatArray
    yaw_rad: FloatArray
    thrust: FloatArray | None
    body_rates_radps: FloatArray | None
    airspeed_cmd_mps: FloatArray

    @property
    def type_mask(self) -> int:
        """SET_ATTITUDE_TARGET type_mask: 1|2|4 ignore body rates, 64 ignore thrust."""
        mask = 0
        if self.body_rates_radps is None:
            mask |= 1 | 2 | 4
        if self.thrust is None:
            mask |= 64
        return mask


@dataclass(frozen=True)
class ControlState:
    """Rate-limiter and throttle-integrator memory of `SetpointController` (per vehicle)."""

    bank_rad: FloatArray
    pitch_rad: FloatArray
    thrust: FloatArray
    airspeed_integral_m: FloatArray
    along_filtered_m: FloatArray = field(default_factory=lambda: np.array(math.nan))
    """The along-track error low-passed for the speed priority (NaN: none yet)."""
    alpha_filtered_rad: FloatArray = field(default_factory=lambda: np.array(math.nan))
    """The measured pitch minus flight path as `ThrottleGains.alpha_filter_tau_s` filters it
    (NaN: none yet)."""

    @staticmethod
    def initial(own: KinematicState, thrust: ArrayLike | None = None) -> ControlState:
        """Start the limiters at the vehicle's present bank and pitch and at ``thrust``.

        ``thrust`` None: the trim throttle at the present airspeed.
        """
        roll, pitch = own.euler_rad[..., 0], own.euler_rad[..., 1]
        thr = trim_throttle(own.airspeed_mps) if thrust is None else np.asarray(thrust, float)
        return ControlState(
            bank_rad=roll,
            pitch_rad=pitch,
            thrust=np.broadcast_to(np.asarray(thr, dtype=np.float64), roll.shape).copy(),
            airspeed_integral_m=np.zeros(roll.shape),
            along_filtered_m=np.full(roll.shape, math.nan),
            alpha_filtered_rad=np.full(roll.shape, math.nan),
        )


@dataclass(frozen=True)
class SetpointController:
    """Acceleration + airspeed command -> limited `AttitudeSetpoint` (paper Eq. 16, Fig. 6)."""

    limits: ControlLimits = field(default_factory=ControlLimits)
    gains: ThrottleGains = field(default_factory=ThrottleGains)
    thrust_mode: ThrustMode = ThrustMode.THROTTLE

    def step(
        self,
        accel_ned_mps2: ArrayLike,
        own: KinematicState,
        airspeed_cmd_mps: ArrayLike,
        dt_s: float,
        state: ControlState,
        *,
        turn_rate_ff_radps: ArrayLike | None = None,
        gamma_ref_rad: ArrayLike | None = None,
        euler_rate_cmd_radps: ArrayLike | None = None,
        along_error_m: ArrayLike | None = None,
    ) -> tuple[AttitudeSetpoint, ControlState]:
        """One control step of ``dt_s`` seconds.

        ``turn_rate_ff_radps``: feed-forward turn rate (rad/s, + right), normally the frontal
        UAV's filtered course rate; ``gamma_ref_rad``: reference flight-path angle (default the
        own one); ``euler_rate_cmd_radps``: attitude-coordination rate command (guidance
        `AttitudeCoordination`), sent as body rates when given; ``along_error_m``: the
        guidance's along-track slot error (m, + behind), for the speed priority of
        `ThrottleGains` (None: not applied).
        """
        accel = np.asarray(accel_ned_mps2, dtype=np.float64)
        v_cmd = np.asarray(airspeed_cmd_mps, dtype=np.float64)
        if (
            accel.shape == (3,)
            and v_cmd.ndim == 0
            and own.pos_ned_m.ndim == 1
            and np.ndim(state.bank_rad) == 0
            and np.ndim(state.pitch_rad) == 0
            and np.ndim(state.thrust) == 0
            and np.ndim(state.airspeed_integral_m) == 0
            and (turn_rate_ff_radps is None or np.ndim(turn_rate_ff_radps) == 0)
            and (gamma_ref_rad is None or np.ndim(gamma_ref_rad) == 0)
            and (euler_rate_cmd_radps is None or np.shape(euler_rate_cmd_radps) == (3,))
            and (along_error_m is None or np.ndim(along_error_m) == 0)
        ):
            return self._step_single(  # `step_floats` checks dt and finiteness
                accel,
                own,
                float(v_cmd),
                dt_s,
                state,
                turn_rate_ff_radps,
                gamma_ref_rad,
                euler_rate_cmd_radps,
                along_error_m,
            )
        if not math.isfinite(dt_s) or dt_s < 0.0:
            raise ValueError(f"SetpointController.step: dt_s must be finite and >= 0, got {dt_s}")
        if not (np.all(np.isfinite(accel)) and np.all(np.isfinite(v_cmd))):
            raise ValueError(
                "SetpointController.step: accel_ned_mps2 and airspeed_cmd_mps must be finite"
            )
        lim, gains = self.limits, self.gains
        vel = own.vel_ned_mps
        pitch, yaw = own.euler_rad[..., 1], own.euler_rad[..., 2]

        ff = 0.0 if turn_rate_ff_radps is None else turn_rate_ff_radps
        bank_target = np.clip(
            bank_from_lateral_accel(accel, vel, ff, gains.g_mps2),
            -lim.bank_max_rad,
            lim.bank_max_rad,
        )
        bank = np.clip(
            rate_limit(state.bank_rad, bank_target, lim.bank_rate_max_radps, dt_s),
            -lim.bank_max_rad,
            lim.bank_max_rad,
        )

        gamma_own = flight_path_angle_rad(vel)
        gamma_ref = gamma_own if gamma_ref_rad is None else np.asarray(gamma_ref_rad)
        alpha_m = pitch - gamma_own
        alpha_f = np.asarray(state.alpha_filtered_rad, dtype=np.float64)
        if gains.alpha_filter_tau_s > 0.0:
            k_a = min(dt_s / gains.alpha_filter_tau_s, 1.0)
            alpha_f = np.where(np.isnan(alpha_f), alpha_m, alpha_f + (alpha_m - alpha_f) * k_a)
        else:
            alpha_f = alpha_m
        alpha = np.clip(alpha_f, ALPHA_MIN_RAD, ALPHA_MAX_RAD)
        pitch_raw = pitch_from_vertical_accel(accel, vel, gamma_ref, alpha, gains.flight_path_tau_s)
        gamma_cmd = pitch_raw - alpha  # the commanded flight path

        integral = state.airspeed_integral_m
        trade = np.zeros(np.shape(pitch_raw))
        along_f = np.asarray(state.along_filtered_m, dtype=np.float64)
        if along_error_m is not None:
            along = np.asarray(along_error_m, dtype=np.float64)
            k = min(dt_s / gains.speed_priority_tau_s, 1.0)
            along_f = np.where(np.isnan(along_f), along, along_f + (along - along_f) * k)
        thrust_out: FloatArray | None
        if self.thrust_mode is ThrustMode.THROTTLE:
            err = v_cmd - own.airspeed_mps
            base = (
                trim_throttle(v_cmd) + gains.kp_per_mps * err + gains.climb_ff_per_rad * gamma_cmd
            )
            raw = base + gains.ki_per_m * integral
            excess = np.maximum(-err - gains.energy_trade_margin_mps, 0.0)
            trading = (raw <= lim.thrust_min) & (excess > 0.0)
            trade = np.where(
                trading,
                np.minimum(gains.energy_trade_rad_per_mps * excess, gains.energy_trade_max_rad),
                0.0,
            )
            if along_error_m is not None:  # overshot and trading: no descent for height
                ahead = along_f < -gains.speed_priority_ahead_m
                trade = trade + np.where(
                    trading & ahead, np.maximum(gamma_ref - gamma_cmd, 0.0), 0.0
                )
            pushing_out = ((raw >= lim.thrust_max) & (err > 0.0)) | (
                (raw <= lim.thrust_min) & (err < 0.0)
            )
            integral = np.where(pushing_out, integral, integral + err * dt_s)
            if gains.ki_per_m > 0.0:
                bound = gains.integral_authority / gains.ki_per_m
                integral = np.clip(integral, -bound, bound)
            thrust_target = np.clip(
                base + gains.ki_per_m * integral, lim.thrust_min, lim.thrust_max
            )
            thrust = np.clip(
                rate_limit(state.thrust, thrust_target, lim.thrust_rate_max_per_s, dt_s),
                lim.thrust_min,
                lim.thrust_max,
            )
            thrust_out = thrust
        else:
            thrust = state.thrust
            thrust_out = None

        pitch_target = np.clip(pitch_raw + trade, lim.pitch_min_rad, lim.pitch_max_rad)
        pitch_cmd = np.clip(
            rate_limit(state.pitch_rad, pitch_target, lim.pitch_rate_max_radps, dt_s),
            lim.pitch_min_rad,
            lim.pitch_max_rad,
        )

        rates_out: FloatArray | None = None
        if euler_rate_cmd_radps is not None:
            rates_out = body_rates_from_euler_rates(bank, pitch_cmd, euler_rate_cmd_radps)

        setpoint = AttitudeSetpoint(
            q_body_to_ned=euler_to_quat(bank, pitch_cmd, yaw),
            roll_rad=np.asarray(bank, dtype=np.float64),
            pitch_rad=np.asarray(pitch_cmd, dtype=np.float64),
            yaw_rad=yaw,
            thrust=thrust_out,
            body_rates_radps=rates_out,
            airspeed_cmd_mps=np.broadcast_to(v_cmd, np.shape(bank)).astype(np.float64),
        )
        new_state = ControlState(
            bank_rad=np.asarray(bank, dtype=np.float64),
            pitch_rad=np.asarray(pitch_cmd, dtype=np.float64),
            thrust=np.asarray(thrust, dtype=np.float64),
            airspeed_integral_m=np.asarray(integral, dtype=np.float64),
            along_filtered_m=np.broadcast_to(along_f, np.shape(bank)).astype(np.float64),
            alpha_filtered_rad=np.broadcast_to(alpha_f, np.shape(bank)).astype(np.float64),
        )
        return setpoint, new_state

    def _step_single(
        self,
        accel: FloatArray,
        own: KinematicState,
        v_cmd: float,
        dt_s: float,
        state: ControlState,
        turn_rate_ff_radps: ArrayLike | None,
        gamma_ref_rad: ArrayLike | None,
        euler_rate_cmd_radps: ArrayLike | None,
        along_error_m: ArrayLike | None = None,
    ) -> tuple[AttitudeSetpoint, ControlState]:
        """`step` for one vehicle: `step_floats` wrapped in arrays."""
        a_n, a_e, a_d = accel.tolist()
        rates: Vec3 | None = None
        if euler_rate_cmd_radps is not None:
            r0, r1, r2 = np.asarray(euler_rate_cmd_radps, dtype=np.float64).tolist()
            rates = (r0, r1, r2)
        sp, nxt = self.step_floats(
            (a_n, a_e, a_d),
            own.scalar(),
            v_cmd,
            dt_s,
            ScalarControlState(
                float(state.bank_rad),
                float(state.pitch_rad),
                float(state.thrust),
                float(state.airspeed_integral_m),
                float(state.along_filtered_m),
                float(state.alpha_filtered_rad),
            ),
            turn_rate_ff_radps=None
            if turn_rate_ff_radps is None
            else _as_float(turn_rate_ff_radps),
            gamma_ref_rad=None if gamma_ref_rad is None else _as_float(gamma_ref_rad),
            euler_rate_cmd_radps=rates,
            along_error_m=None if along_error_m is None else _as_float(along_error_m),
        )
        new_state = ControlState(
            bank_rad=np.array(nxt.bank_rad),
            pitch_rad=np.array(nxt.pitch_rad),
            thrust=np.array(nxt.thrust),
            airspeed_integral_m=np.array(nxt.airspeed_integral_m),
            along_filtered_m=np.array(nxt.along_filtered_m),
            alpha_filtered_rad=np.array(nxt.alpha_filtered_rad),
        )
        return sp.to_setpoint(), new_state

    def step_floats(
        self,
        accel_ned_mps2: Vec3,
        own: ScalarKinematics,
        airspeed_cmd_mps: float,
        dt_s: float,
        state: ScalarControlState,
        *,
        turn_rate_ff_radps: float | None = None,
        gamma_ref_rad: float | None = None,
        euler_rate_cmd_radps: Vec3 | None = None,
        along_error_m: float | None = None,
    ) -> tuple[ScalarSetpoint, ScalarControlState]:
        """`step` for one vehicle with floats: the array code's equations in the same order."""
        v_cmd = airspeed_cmd_mps
        if not math.isfinite(dt_s) or dt_s < 0.0:
            raise ValueError(f"SetpointController.step: dt_s must be finite and >= 0, got {dt_s}")
        a_n, a_e, a_d = accel_ned_mps2
        if not (
            math.isfinite(a_n)
            and math.isfinite(a_e)
            and math.isfinite(a_d)
            and math.isfinite(v_cmd)
        ):
            raise ValueError(
                "SetpointController.step: accel_ned_mps2 and airspeed_cmd_mps must be finite"
            )
        lim, gains = self.limits, self.gains
        v_n, v_e, v_d = own.vel_ned_mps
        _, pitch, yaw = own.euler_rad

        # bank: coordinated turn on the horizontal lateral component plus turn feed-forward
        ff = 0.0 if turn_rate_ff_radps is None else turn_rate_ff_radps
        v_h = math.hypot(v_n, v_e)
        if v_h > _EPS_SPEED_MPS:
            a_lat = a_n * (-v_e / v_h) + a_e * (v_n / v_h)
        else:
            a_lat = a_e  # right = east when not moving
        a_lat += v_h * ff
        b_max = lim.bank_max_rad
        bank_target = min(max(math.atan2(a_lat, gains.g_mps2), -b_max), b_max)
        bank = _rate_limit_single(state.bank_rad, bank_target, lim.bank_rate_max_radps, dt_s)
        bank = min(max(bank, -b_max), b_max)

        # the commanded flight path: the reference's plus the vertical acceleration's share
        gamma_own = math.atan2(-v_d, v_h)
        gamma_r = gamma_own if gamma_ref_rad is None else gamma_ref_rad
        alpha_f = pitch - gamma_own
        if gains.alpha_filter_tau_s > 0.0 and not math.isnan(state.alpha_filtered_rad):
            prev = state.alpha_filtered_rad
            alpha_f = prev + (alpha_f - prev) * min(dt_s / gains.alpha_filter_tau_s, 1.0)
        alpha = min(max(alpha_f, ALPHA_MIN_RAD), ALPHA_MAX_RAD)
        speed = math.sqrt(v_n * v_n + v_e * v_e + v_d * v_d)
        dgamma = -a_d * gains.flight_path_tau_s / speed if speed > _EPS_SPEED_MPS else 0.0
        gamma_cmd = gamma_r + dgamma

        # thrust: PI on airspeed around the trim throttle plus the climb's share, anti-windup,
        # rate limit; at minimum throttle and too fast, the excess goes to pitch (energy trade)
        integral = state.airspeed_integral_m
        thrust = state.thrust
        thrust_out: float | None = None
        trade = 0.0
        along_f = state.along_filtered_m
        if along_error_m is not None:
            if math.isnan(along_f):
                along_f = along_error_m
            else:
                along_f += (along_error_m - along_f) * min(dt_s / gains.speed_priority_tau_s, 1.0)
        if self.thrust_mode is ThrustMode.THROTTLE:
            err = v_cmd - own.airspeed_mps
            base = (
                _trim_throttle_single(v_cmd)
                + gains.kp_per_mps * err
                + gains.climb_ff_per_rad * gamma_cmd
            )
            raw = base + gains.ki_per_m * integral
            excess = -err - gains.energy_trade_margin_mps
            if raw <= lim.thrust_min and excess > 0.0:
                trade = min(gains.energy_trade_rad_per_mps * excess, gains.energy_trade_max_rad)
                ahead = along_error_m is not None and along_f < -gains.speed_priority_ahead_m
                if ahead and dgamma < 0.0:  # overshot and trading: no descent for height
                    trade -= dgamma
            pushing_out = (raw >= lim.thrust_max and err > 0.0) or (
                raw <= lim.thrust_min and err < 0.0
            )
            if not pushing_out:
                integral = integral + err * dt_s
            if gains.ki_per_m > 0.0:
                bound = gains.integral_authority / gains.ki_per_m
                integral = min(max(integral, -bound), bound)
            t_min, t_max = lim.thrust_min, lim.thrust_max
            thrust_target = min(max(base + gains.ki_per_m * integral, t_min), t_max)
            thrust = _rate_limit_single(thrust, thrust_target, lim.thrust_rate_max_per_s, dt_s)
            thrust = min(max(thrust, t_min), t_max)
            thrust_out = thrust

        # pitch: reference flight path + angle of attack + the vertical acceleration's share
        p_min, p_max = lim.pitch_min_rad, lim.pitch_max_rad
        pitch_target = min(max(gamma_cmd + alpha + trade, p_min), p_max)
        pitch_cmd = _rate_limit_single(
            state.pitch_rad, pitch_target, lim.pitch_rate_max_radps, dt_s
        )
        pitch_cmd = min(max(pitch_cmd, p_min), p_max)

        rates_out: Vec3 | None = None
        if euler_rate_cmd_radps is not None:
            d_phi, d_theta, d_psi = euler_rate_cmd_radps
            sf, cf = math.sin(bank), math.cos(bank)
            st, ct = math.sin(pitch_cmd), math.cos(pitch_cmd)
            rates_out = (
                d_phi - d_psi * st,
                d_theta * cf + d_psi * sf * ct,
                -d_theta * sf + d_psi * cf * ct,
            )
        setpoint = ScalarSetpoint(
            euler_to_unit_quat(bank, pitch_cmd, yaw),
            bank,
            pitch_cmd,
            yaw,
            thrust_out,
            rates_out,
            v_cmd,
        )
        return setpoint, ScalarControlState(bank, pitch_cmd, thrust, integral, along_f, alpha_f)


class ScalarControlState(NamedTuple):
    """`ControlState` of one vehicle as floats (same names)."""

    bank_rad: float
    pitch_rad: float
    thrust: float
    airspeed_integral_m: float
    along_filtered_m: float = math.nan
    alpha_filtered_rad: float = math.nan

    @staticmethod
    def initial(own: ScalarKinematics, thrust: float | None = None) -> ScalarControlState:
        """`ControlState.initial` for one vehicle: present bank and pitch, trim throttle."""
        thr = _trim_throttle_single(own.airspeed_mps) if thrust is None else float(thrust)
        return ScalarControlState(own.euler_rad[0], own.euler_rad[1], thr, 0.0)


class ScalarSetpoint(NamedTuple):
    """`AttitudeSetpoint` of one vehicle as floats (what SET_ATTITUDE_TARGET carries)."""

    q_body_to_ned: tuple[float, float, float, float]
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    thrust: float | None
    body_rates_radps: Vec3 | None
    airspeed_cmd_mps: float

    @staticmethod
    def from_setpoint(sp: AttitudeSetpoint) -> ScalarSetpoint:
        """An unbatched `AttitudeSetpoint` as floats."""
        w, x, y, z = np.asarray(sp.q_body_to_ned, dtype=np.float64).tolist()
        rates: Vec3 | None = None
        if sp.body_rates_radps is not None:
            r0, r1, r2 = np.asarray(sp.body_rates_radps, dtype=np.float64).tolist()
            rates = (r0, r1, r2)
        return ScalarSetpoint(
            (w, x, y, z),
            float(sp.roll_rad),
            float(sp.pitch_rad),
            float(sp.yaw_rad),
            None if sp.thrust is None else float(sp.thrust),
            rates,
            float(sp.airspeed_cmd_mps),
        )

    def to_setpoint(self) -> AttitudeSetpoint:
        """The same setpoint with array fields."""
        return AttitudeSetpoint(
            q_body_to_ned=np.array(self.q_body_to_ned),
            roll_rad=np.array(self.roll_rad),
            pitch_rad=np.array(self.pitch_rad),
            yaw_rad=np.array(self.yaw_rad),
            thrust=None if self.thrust is None else np.array(self.thrust),
            body_rates_radps=None
            if self.body_rates_radps is None
            else np.array(self.body_rates_radps),
            airspeed_cmd_mps=np.array(self.airspeed_cmd_mps),
        )


def _as_float(x: ArrayLike) -> float:
    return float(np.asarray(x, dtype=np.float64))


ALPHA_MIN_RAD = math.radians(-20.0)
ALPHA_MAX_RAD = math.radians(15.0)
"""The range of the measured ``α = θ − γ`` (pitch minus the *inertial* flight path) that the
pitch command adds to the commanded flight path. In still air it is the angle of attack, a
few degrees; in a vertical gust ``w`` it also holds the gust's share, about ``−w/V``: to fly
level through a 6 m/s updraft at 25 m/s the air meets the wing 14° from below, so the nose
sits about 11° below the flight path (14° less a 3° angle of attack), and the command must
follow it there. The floor was −5° (calm-air angles of attack); in
moderate turbulence it cut the pitch command off in every strong updraft, so the follower
rose with the air, 4–9 m above its slot (`v5_straight_east_moderate`, seed 1: height error
2.8 → 1.7 m standard deviation for UAV 2 with −20°). −20° covers an updraft of about 10 m/s
at 25 m/s (3σ of moderate turbulence); the pitch limits (±25°) bound the command anyway. The
ceiling stays at 15°: near the stall a larger reading must not raise the nose further."""


def _rate_limit_single(previous: float, target: float, rate_max_per_s: float, dt_s: float) -> float:
    """Scalar `rate_limit`."""
    step = rate_max_per_s * dt_s
    return previous + min(max(target - previous, -step), step)


def _trim_throttle_single(airspeed_mps: float) -> float:
    """Scalar `trim_throttle`: linear in the table, constant outside it."""
    table = TRIM_THROTTLE_TABLE
    if airspeed_mps <= table[0][0]:
        return table[0][1]
    for (v0, t0), (v1, t1) in itertools.pairwise(table):
        if airspeed_mps <= v1:
            if airspeed_mps == v1:
                return t1
            return t0 + (t1 - t0) / (v1 - v0) * (airspeed_mps - v0)
    return table[-1][1]
