"""Formation guidance core: virtual leader, carrot aim point, pure pursuit and comparison laws.

Pure maths after Haghighi et al. (JATM 2019): the virtual leader of Eq. 12–14,
the pure-pursuit acceleration of Eq. 15, the along-track speed loop behind Eq. 7, 11 and 16,
and the attitude coordination of Eq. 17–22. The comparison laws of the paper's Tables 1–3
(PN, NGL after Park, Deyst & How 2004, PID on the slot error) sit behind one `GuidanceLaw`
protocol so they can be swapped on the same runs.

Frames and units: positions ``pos_ned_m`` and velocities ``vel_ned_mps`` in the swarm's local
NED frame (see `swarm_companion.frames`), accelerations ``accel_ned_mps2`` in NED, attitude as
``q_body_to_ned`` ``[w, x, y, z]``, body rates ``omega_body_radps`` ``[p, q, r]``. Every function
takes one vehicle (vectors of shape (3,)) or a batch (shape (n, 3)); leading axes broadcast.

No I/O, no clock reads, no random numbers: time steps ``dt_s`` and all memory are passed in
and returned explicitly, so the daemon, a batch engine and the tests share the same code.

Speed: `guidance_step` for one follower (every input unbatched) runs a scalar path written
with the `math` module, the same equations as the array path in the same order, so the two
agree to round-off (``tests/test_hotpath.py`` compares them on random inputs). numpy's
per-call overhead on 3-vectors made the array path cost about 0.3 ms per step; the daemon
steps one vehicle 50 times a second, and that time is latency between a neighbour's state
and the setpoint it causes.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from swarm_companion.frames import FloatArray, heading_dcm, quat_to_dcm, unit_quat_to_dcm_rows
from swarm_companion.guard import SeparationGuard
from swarm_companion.kinematics import (
    EPS_SPEED_MPS,
    MIN_COURSE_SPEED_MPS,
    KinematicState,
    ScalarKinematics,
    Vec3,
    as_vec3,
    check_dt,
    dot,
    norm,
    norm3,
    scalar_of,
)
from swarm_companion.laws import GuidanceLaw, LawState, PurePursuit, pure_pursuit_floats
from swarm_companion.reference import ReferenceFilter

__all__ = [
    "AttitudeCoordination",
    "CoordinationState",
    "GuidanceConfig",
    "GuidanceOutput",
    "GuidanceState",
    "ScalarGuidance",
    "SlotFrame",
    "SpeedLoop",
    "SpeedLoopState",
    "aim_point_ned",
    "along_track_error_m",
    "along_track_rate_mps",
    "cross_track_distance_m",
    "euler_rates_from_body_rates",
    "follower_guidance_floats",
    "guidance_step",
    "slot_frame_dcm",
    "slot_velocity_ned",
    "virtual_leader_ned",
]

# --------------------------------------------------------------------------- virtual leader


class SlotFrame(enum.Enum):
    """Frame in which a slot offset (x forward, y right, z down) is given.

    ``BODY``: the frontal UAV's full body frame, rotated by its DCM (paper Eq. 12–14). In a
    bank of ``phi`` a wingman ``y`` to the side moves ``y·sin(phi)`` up or down: about 15 m for
    30 m at 30° of bank, but only 0.3 m in the paper's R = 4 km turns (bank ≈ 0.6°).
    ``HEADING``: a level frame turned by the frontal UAV's yaw only; the slot stays level in
    banks and climbs. The default: tight turns and pitch changes do not throw wingmen
    vertically, and the slot follows where the nose points, as a pilot would fly it.
    ``COURSE``: a level frame along the frontal UAV's ground track (falls back to the heading
    below 1 m/s of horizontal ground speed); in a crosswind it keeps the slot behind along
    the track instead of behind the crabbed nose.
    ``FORMATION``: a level frame along the acting *leader's* ground track, placed at the
    frontal UAV's position: the V's orientation comes from the head of the formation, its
    spacing from the UAV in front. For a follower of the leader it is ``COURSE``. A second-row
    follower in ``COURSE`` turns its slot with every correction of its frontal UAV (a row-1
    wingman weaving ±40° to shed speed swings a 42 m offset by 30 m); in ``FORMATION`` it
    only follows where that UAV *is*. The companion builds this frame (`reference.
    on_leader_course`) and the guidance then reads it as ``COURSE``; it falls back to the
    frontal UAV's course while the leader's state is missing.
    """

    BODY = "body"
    HEADING = "heading"
    COURSE = "course"
    FORMATION = "formation"


_COURSE_FRAMES = (SlotFrame.COURSE, SlotFrame.FORMATION)
"""Frames turned by a ground track (the frontal's own, or the leader's carried into its state)."""


def slot_frame_dcm(frontal: KinematicState, frame: SlotFrame = SlotFrame.HEADING) -> FloatArray:
    """Rotation (..., 3, 3) from the slot frame of ``frame`` to NED for the frontal UAV."""
    if frame is SlotFrame.BODY:
        return frontal.dcm_body_to_ned
    yaw = frontal.euler_rad[..., 2]
    if frame in _COURSE_FRAMES:
        v = frontal.vel_ned_mps
        course = np.arctan2(v[..., 1], v[..., 0])
        moving = np.hypot(v[..., 0], v[..., 1]) >= MIN_COURSE_SPEED_MPS
        yaw = np.where(moving, course, yaw)
    return heading_dcm(yaw)


def virtual_leader_ned(
    frontal: KinematicState,
    slot_offset_m: ArrayLike,
    frame: SlotFrame = SlotFrame.HEADING,
) -> FloatArray:
    """Slot (virtual leader) position ``pos_ned_m`` (..., 3), paper Eq. 12–14.

    ``slot_offset_m`` (..., 3) is where the follower should be relative to its frontal UAV,
    in ``frame`` axes: x forward, y right, z down, metres; a wingman sits behind, so its x is
    negative (e.g. ``[-30, 30, 0]`` is 30 m behind and 30 m right). The paper writes the
    reference as leader minus follower (Eq. 11, 14); this function uses follower minus
    leader, so the slot is ``pos_L + R · offset``.
    """
    offset = as_vec3(slot_offset_m, "slot_offset_m")
    rot = slot_frame_dcm(frontal, frame)
    return np.asarray(
        frontal.pos_ned_m + np.einsum("...ij,...j->...i", rot, offset), dtype=np.float64
    )


def euler_rates_from_body_rates(
    roll_rad: ArrayLike, pitch_rad: ArrayLike, omega_body_radps: ArrayLike
) -> FloatArray:
    """Euler angle rates ``[roll_dot, pitch_dot, yaw_dot]`` (..., 3) in rad/s, paper Eq. 17–19.

    ``omega_body_radps`` is ``[p, q, r]``. Pitch is clipped to ±89.9° so the result stays
    finite at gimbal lock (where yaw and roll rates are not separable anyway).
    """
    w = as_vec3(omega_body_radps, "omega_body_radps")
    phi = np.asarray(roll_rad, dtype=np.float64)
    theta = np.clip(np.asarray(pitch_rad, dtype=np.float64), -1.5690509, 1.5690509)
    p, q, r = w[..., 0], w[..., 1], w[..., 2]
    sf, cf = np.sin(phi), np.cos(phi)
    tt, ct = np.tan(theta), np.cos(theta)
    roll_dot = p + q * sf * tt + r * cf * tt
    pitch_dot = q * cf - r * sf
    yaw_dot = (q * sf + r * cf) / ct
    return np.stack(np.broadcast_arrays(roll_dot, pitch_dot, yaw_dot), axis=-1)


def _frame_turn_rate_radps(frontal: KinematicState, frame: SlotFrame) -> FloatArray:
    """Yaw rate of the level slot frame (rad/s, + turning right); 0 when rates are unknown."""
    if frontal.omega_body_radps is None:
        return np.zeros(frontal.batch_shape)
    euler = frontal.euler_rad
    roll, pitch = euler[..., 0], euler[..., 1]
    return np.asarray(
        euler_rates_from_body_rates(roll, pitch, frontal.omega_body_radps)[..., 2],
        dtype=np.float64,
    )


def slot_velocity_ned(
    frontal: KinematicState,
    slot_offset_m: ArrayLike,
    frame: SlotFrame = SlotFrame.HEADING,
) -> FloatArray:
    """Ground velocity ``vel_ned_mps`` (..., 3) of the slot point.

    The frontal UAV's velocity plus the rotation of the offset with the frame's yaw rate
    (from the body rates, Eq. 19; no rotation term when they are unknown). A wingman on
    the outside of a turn of radius R must fly at ``V·(R + y)/R``; this is that speed.
    Roll and pitch rates of the ``BODY`` frame are neglected.
    """
    offset = as_vec3(slot_offset_m, "slot_offset_m")
    rot = slot_frame_dcm(frontal, frame)
    offset_ned = np.einsum("...ij,...j->...i", rot, offset)
    yaw_rate = _frame_turn_rate_radps(frontal, frame)
    # omega = [0, 0, yaw_rate] (NED, down axis): omega x r = yaw_rate · (-r_e, r_n, 0).
    spin = np.stack(
        np.broadcast_arrays(
            -yaw_rate * offset_ned[..., 1], yaw_rate * offset_ned[..., 0], 0.0 * yaw_rate
        ),
        axis=-1,
    )
    return np.asarray(frontal.vel_ned_mps + spin, dtype=np.float64)


def aim_point_ned(
    slot_ned_m: ArrayLike, slot_vel_ned_mps: ArrayLike, lead_time_s: float = 2.0
) -> FloatArray:
    """The "carrot": the slot moved ``lead_time_s`` ahead along its velocity, ``pos_ned_m``.

    Pursuing the slot itself is singular once the follower sits on it (the line of sight
    swings with every metre of error: an 8–10 m weave in docs/guidance.md); a point 1–3 s
    ahead gives a well-damped approach (0.4 m RMS there). Paparazzi's formation module uses a
    2 s carrot. ``lead_time_s`` = 0 gives the slot itself.
    """
    if not math.isfinite(lead_time_s) or lead_time_s < 0.0:
        raise ValueError(f"lead_time_s must be finite and >= 0, got {lead_time_s}")
    slot = as_vec3(slot_ned_m, "slot_ned_m")
    vel = as_vec3(slot_vel_ned_mps, "slot_vel_ned_mps")
    return np.asarray(slot + lead_time_s * vel, dtype=np.float64)


def along_track_error_m(
    own_pos_ned_m: ArrayLike, slot_ned_m: ArrayLike, track_vel_ned_mps: ArrayLike
) -> FloatArray:
    """Along-track slot error (...) in metres: positive when the follower is behind its slot.

    Measured along the horizontal direction of ``track_vel_ned_mps`` (normally the slot's or
    the frontal UAV's ground velocity). Zero when that velocity has no horizontal part.
    """
    own = as_vec3(own_pos_ned_m, "own_pos_ned_m")
    slot = as_vec3(slot_ned_m, "slot_ned_m")
    v = as_vec3(track_vel_ned_mps, "track_vel_ned_mps")
    v_h = v * np.array([1.0, 1.0, 0.0])
    speed = norm(v_h)
    safe = np.where(speed > EPS_SPEED_MPS, speed, 1.0)
    along = dot(slot - own, v_h) / safe
    return np.asarray(np.where(speed > EPS_SPEED_MPS, along, 0.0), dtype=np.float64)


def cross_track_distance_m(
    own_pos_ned_m: ArrayLike, slot_ned_m: ArrayLike, track_vel_ned_mps: ArrayLike
) -> FloatArray:
    """Horizontal distance (...) in metres from the follower to its slot's track line: the part
    of the horizontal slot error perpendicular to ``track_vel_ned_mps`` (all of it when that
    velocity has no horizontal part). Always >= 0."""
    own = as_vec3(own_pos_ned_m, "own_pos_ned_m")
    slot = as_vec3(slot_ned_m, "slot_ned_m")
    d = (slot - own) * np.array([1.0, 1.0, 0.0])
    along = along_track_error_m(own, slot, track_vel_ned_mps)
    return np.asarray(np.sqrt(np.maximum(dot(d, d) - along * along, 0.0)), dtype=np.float64)


def along_track_rate_mps(own_vel_ned_mps: ArrayLike, slot_vel_ned_mps: ArrayLike) -> FloatArray:
    """Rate of `along_track_error_m` (...) in m/s: slot minus own ground velocity, along track.

    The track direction is the slot velocity's horizontal part; zero when it has none.
    """
    own = as_vec3(own_vel_ned_mps, "own_vel_ned_mps")
    v = as_vec3(slot_vel_ned_mps, "slot_vel_ned_mps")
    return along_track_error_m(own, v, v)


# --------------------------------------------------------------------------- speed loop


@dataclass(frozen=True)
class SpeedLoopState:
    """Integral of the along-track slot error, m·s (..., one per vehicle)."""

    integral_m_s: FloatArray

    @staticmethod
    def zeros(batch_shape: tuple[int, ...] = ()) -> SpeedLoopState:
        return SpeedLoopState(integral_m_s=np.zeros(batch_shape))


@dataclass(frozen=True)
class SpeedLoop:
    """Along-track channel (paper Eq. 7, 11, 16): commanded airspeed that closes the slot gap.

    ``V_c = V_ff + Kp·e + Kd·ė + Ki·∫e dt``, clamped to ``[min_airspeed_mps, max_airspeed_mps]``,
    with e the along-track error (m, + when behind the slot), ė its rate (m/s, the slot's
    along-track ground speed minus the follower's, `along_track_rate_mps`) and the
    feed-forward V_ff the airspeed that moves the follower at the slot's ground velocity in its
    own wind (``wind_feedforward``, default; `feedforward_airspeed_mps`), or, with it off, the
    frontal UAV's airspeed plus the extra ground speed the slot needs in a turn (outside
    wingman ``V·(R+y)/R``). Far behind, the command sits at the maximum so the follower closes
    as fast as the airframe allows; at the slot it matches the slot's ground speed.

    The wind feed-forward matters in gusts: the slot moves at the frontal UAV's *ground*
    speed, and the follower's own gusts change its ground speed at a held airspeed; with the
    frontal's airspeed as feed-forward, both reached the along-track error only through Kp.

    With the airspeed following V_c through a lag τ the error obeys
    ``τ·ë + (1 + Kd)·ė + Kp·e = 0``: the defaults Kp 0.6 1/s (10 m behind → +6 m/s) and
    Kd 1.2 give ζ ≈ 1 for τ = 2 s (and more damping for the 0.3 s of the default throttle
    loop). Ki 0.01 1/s² removes steady offsets (e.g. in turns).
    Anti-windup: the integral only runs within ``integral_zone_m`` (3 m) of the slot, only
    when the unclamped command is inside the limits or the error drives it back inside
    (conditional integration), and is clamped to ±``(max - min)/Ki``. The zone is narrow
    because the integral must learn the steady offset, not the join: with a 10 m zone a
    follower's closing and overshoot inside it wound the integral to −40…−60 m·s in light
    turbulence, which then held it a metre behind its slot for minutes (−0.6 m/s of command
    unwinding at about 1 m·s per second). Limits 15–36 m/s (the
    Aerosonde's level top speed is about 37 m/s, docs/aerosonde.md).

    Far to the side of its slot the along-track error alone would mislead: a follower level
    with its slot but a kilometre abeam (the leader turned toward it) would slow to the minimum
    and crawl across. The cross-track distance c (horizontal, perpendicular to the slot's track)
    sets a floor, ``V_ff + Kc·(c − c0)`` beyond ``cross_zone_m`` c0 (50 m), with
    ``cross_gain_per_s`` Kc 0.3 1/s: far abeam the follower crosses at top speed, and within
    c0 of its track the along-track loop alone governs (holding is not touched).

    Behind its slot and closing, the follower must be able to stop: at idle the Aerosonde
    sheds airspeed by drag alone, about 1 m/s² at 20 m/s (more when faster, as V²). So the
    command is capped where the closing speed c = −ė exceeds ``√(2·a·e)``, ``a`` =
    ``brake_mps2`` (1 m/s²): ``V_c ≤ V_ff + c_max + Kd·(c_max − c)``, which holds the closing
    speed at c_max. Within about 27 m of the slot the linear law asks for less and governs;
    500 m behind the cap is 32 m/s of closing, above what the airframe has. Without it a
    follower joining at 36 m/s in moderate turbulence flew 40–70 m through its slot.
    ``brake_mps2 = 0`` turns the cap off.
    """

    kp_per_s: float = 0.6
    kd: float = 1.2
    ki_per_s2: float = 0.01
    integral_zone_m: float = 3.0
    min_airspeed_mps: float = 15.0
    max_airspeed_mps: float = 36.0
    cross_gain_per_s: float = 0.3
    cross_zone_m: float = 50.0
    wind_feedforward: bool = True
    brake_mps2: float = 1.0

    def __post_init__(self) -> None:
        if not (0.0 < self.min_airspeed_mps < self.max_airspeed_mps):
            raise ValueError(
                "SpeedLoop: need 0 < min_airspeed_mps < max_airspeed_mps, got "
                f"{self.min_airspeed_mps}, {self.max_airspeed_mps}"
            )
        gains = (self.kp_per_s, self.kd, self.ki_per_s2, self.integral_zone_m)
        if min(*gains, self.cross_gain_per_s, self.cross_zone_m, self.brake_mps2) < 0.0:
            raise ValueError(
                "SpeedLoop: kp_per_s, kd, ki_per_s2, integral_zone_m, cross_gain_per_s,"
                " cross_zone_m and brake_mps2 must be >= 0"
            )

    def command(
        self,
        along_error_m: ArrayLike,
        along_rate_mps: ArrayLike,
        feedforward_airspeed_mps: ArrayLike,
        dt_s: float,
        state: SpeedLoopState,
        cross_track_m: ArrayLike = 0.0,
    ) -> tuple[FloatArray, SpeedLoopState]:
        """Commanded airspeed (...) in m/s and the next state, from the along-track error and
        the cross-track distance (m, >= 0)."""
        check_dt(dt_s)
        err = np.asarray(along_error_m, dtype=np.float64)
        rate = np.asarray(along_rate_mps, dtype=np.float64)
        ff = np.asarray(feedforward_airspeed_mps, dtype=np.float64)
        if not (np.isfinite(err).all() and np.isfinite(rate).all() and np.isfinite(ff).all()):
            raise ValueError(
                "SpeedLoop.command: along_error_m, along_rate_mps and the feed-forward must be finite"
            )
        lo, hi = self.min_airspeed_mps, self.max_airspeed_mps
        base = ff + self.kp_per_s * err + self.kd * rate
        if self.brake_mps2 > 0.0:
            # behind and closing faster than drag can stop in the distance left: brake now
            c_max = np.sqrt(2.0 * self.brake_mps2 * np.maximum(err, 0.0))
            cap = ff + c_max + self.kd * (c_max + rate)
            base = np.where(err > 0.0, np.minimum(base, cap), base)
        raw = base + self.ki_per_s2 * state.integral_m_s
        # Conditional integration: freeze while saturated and the error pushes further out.
        pushing_out = ((raw >= hi) & (err > 0.0)) | ((raw <= lo) & (err < 0.0))
        frozen = pushing_out | (np.abs(err) > self.integral_zone_m)
        integral = np.where(frozen, state.integral_m_s, state.integral_m_s + err * dt_s)
        if self.ki_per_s2 > 0.0:
            bound = (hi - lo) / self.ki_per_s2
            integral = np.clip(integral, -bound, bound)
        cross = np.asarray(cross_track_m, dtype=np.float64)
        floor = lo + self.cross_gain_per_s * np.maximum(cross - self.cross_zone_m, 0.0)
        cmd = np.clip(np.maximum(base + self.ki_per_s2 * integral, floor), lo, hi)
        return np.asarray(cmd, dtype=np.float64), SpeedLoopState(
            integral_m_s=np.asarray(integral, dtype=np.float64)
        )

    def feedforward_airspeed_mps(
        self,
        frontal: KinematicState,
        slot_vel_ned_mps: ArrayLike,
        own: KinematicState | None = None,
    ) -> FloatArray:
        """The airspeed that would move the follower with its slot (m/s).

        With ``wind_feedforward`` (and ``own`` given): ``|v_slot − w|``, the air velocity the
        slot's ground velocity needs in the follower's own wind ``w`` (horizontal, estimated as
        its ground velocity minus its airspeed along its heading, gusts included). Otherwise
        the frontal UAV's airspeed plus the slot's extra ground speed over the frontal's.
        """
        v_slot = as_vec3(slot_vel_ned_mps, "slot_vel_ned_mps")
        if self.wind_feedforward and own is not None:
            w = own_wind_ned(own)
            return norm(v_slot - w)
        extra = norm(v_slot) - norm(frontal.vel_ned_mps)
        return np.asarray(frontal.airspeed_mps + extra, dtype=np.float64)


def own_wind_ned(own: KinematicState) -> FloatArray:
    """Horizontal wind (..., 3), NED m/s, down 0: ground velocity minus airspeed along the heading
    (``Va·cos θ·(cos ψ, sin ψ)``; sideslip and angle of attack neglected)."""
    dcm = quat_to_dcm(own.q_body_to_ned)
    x_body = dcm[..., :, 0]  # the body x axis in NED
    h = np.hypot(x_body[..., 0], x_body[..., 1])
    cos_psi = np.where(h > 0.0, x_body[..., 0] / np.where(h > 0.0, h, 1.0), 1.0)
    sin_psi = np.where(h > 0.0, x_body[..., 1] / np.where(h > 0.0, h, 1.0), 0.0)
    va_h = own.airspeed_mps * h
    w = np.stack(
        [
            own.vel_ned_mps[..., 0] - va_h * cos_psi,
            own.vel_ned_mps[..., 1] - va_h * sin_psi,
            np.zeros_like(va_h),
        ],
        axis=-1,
    )
    return np.asarray(w, dtype=np.float64)


# --------------------------------------------------------------------------- coordination


@dataclass(frozen=True)
class CoordinationState:
    """Low-passed frontal Euler rates ``[roll_dot, pitch_dot, yaw_dot]`` (..., 3), rad/s."""

    frontal_euler_rate_radps: FloatArray

    @staticmethod
    def zeros(batch_shape: tuple[int, ...] = ()) -> CoordinationState:
        return CoordinationState(frontal_euler_rate_radps=np.zeros((*batch_shape, 3)))


@dataclass(frozen=True)
class AttitudeCoordination:
    """Attitude coordination with the frontal UAV (paper Eq. 17–22), separate from guidance.

    Eq. 20–22 are first-order filters pulling the follower's attitude toward the frontal
    UAV's. Here, per Euler angle Θ ∈ (roll, pitch, yaw) with time constant τ:

    - the frontal UAV's Euler rates (Eq. 17–19 from its body rates) pass a first-order
      low-pass of time constant ``rate_filter_tau_s`` (its state is `CoordinationState`);
      the filtered yaw rate is the turn feed-forward of the bank command
      (`swarm_companion.control`), whether coordination is on or not;
    - with ``enabled``, the coordination rate command is ``Θ̇_c = Θ̇_L,filtered + (Θ_L − Θ_F)/τ_Θ``
      (match the frontal UAV's rate, close the angle difference with time constant τ_Θ),
      and it reaches the autopilot as the body-rate feed-forward of SET_ATTITUDE_TARGET.

    Off by default (the command is then zero and no body rates are sent): the rate command
    pulls the follower's roll toward the frontal UAV's, against the bank the guidance asks
    for, and it hands every gust the frontal UAV meets on down the chain. Defaults when on:
    τ_roll 1 s, τ_pitch 2 s, τ_yaw 4 s (slower than the guidance loop, ωn ≈ 0.9 rad/s);
    rate filter 0.2 s.
    """

    tau_roll_s: float = 1.0
    tau_pitch_s: float = 2.0
    tau_yaw_s: float = 4.0
    rate_filter_tau_s: float = 0.2
    enabled: bool = False

    def __post_init__(self) -> None:
        taus = (self.tau_roll_s, self.tau_pitch_s, self.tau_yaw_s)
        if any(not math.isfinite(t) or t <= 0.0 for t in (*taus, self.rate_filter_tau_s)):
            raise ValueError("AttitudeCoordination: every time constant must be finite and > 0")

    def command(
        self,
        own: KinematicState,
        frontal: KinematicState,
        dt_s: float,
        state: CoordinationState,
    ) -> tuple[FloatArray, CoordinationState]:
        """Euler-rate command ``[roll_dot, pitch_dot, yaw_dot]`` (..., 3) rad/s, next state.

        The command is zero when coordination is off; the filter runs either way.
        """
        check_dt(dt_s)
        euler_l = frontal.euler_rad
        euler_f = own.euler_rad
        if frontal.omega_body_radps is None:
            rate_l = np.zeros((*frontal.batch_shape, 3))
        else:
            rate_l = euler_rates_from_body_rates(
                euler_l[..., 0], euler_l[..., 1], frontal.omega_body_radps
            )
        alpha = 1.0 - math.exp(-dt_s / self.rate_filter_tau_s)
        filt = state.frontal_euler_rate_radps + alpha * (rate_l - state.frontal_euler_rate_radps)
        diff = euler_l - euler_f
        diff[..., 0] = _wrap_pi(diff[..., 0])
        diff[..., 2] = _wrap_pi(diff[..., 2])
        taus = np.array([self.tau_roll_s, self.tau_pitch_s, self.tau_yaw_s])
        cmd = filt + diff / taus if self.enabled else np.zeros_like(filt)
        return np.asarray(cmd, dtype=np.float64), CoordinationState(
            frontal_euler_rate_radps=np.asarray(filt, dtype=np.float64)
        )


def _wrap_pi(angle_rad: FloatArray) -> FloatArray:
    return np.asarray((angle_rad + np.pi) % (2.0 * np.pi) - np.pi, dtype=np.float64)


# --------------------------------------------------------------------------- one guidance step


@dataclass(frozen=True)
class JoinRules:
    """How a follower far from its slot comes back to it without passing through the others.

    *From the side* (off by default). Pure pursuit of a carrot ``lead_time_s`` ahead of a slot
    that is far abeam points the follower almost straight at the slot's track; at the top
    airspeed its turn circle (35²/(g·tan 35°) ≈ 180 m) can carry it across the track and
    through the far wing of the V. ``intercept_ratio`` r > 0 puts the carrot at least r times
    the cross-track distance ahead of the slot, so that the follower closes the track at an
    intercept angle of at most atan(1/r) and turns onto it, as a path-following autopilot
    captures a track (near the track, less than ``lead_time_s``·V/r off it, the carrot is
    unchanged). Measured in the simulator it does not pay its way yet: r = 1.5 helped two of
    three follower returns in moderate turbulence with independent gust streams, but it made
    the joins of the straight-north scenario weave (minimum separation 23 m in calm air,
    6.8 m in light turbulence, against 42 m and 40 m without it), so it is 0.

    *From ahead.* A follower that overshoots its slot (an updraft it could not shed at idle,
    a join that arrived too fast) is beside or ahead of the UAVs its slot is referenced to;
    slowing down alone lets the formation slide past it, and pure pursuit of a slot now
    *behind* it would turn it round through the row behind. So, once it is more than
    ``ahead_margin_m`` (5 m) ahead of its slot along the frontal UAV's track, its slot is moved
    outward, away from the formation's axis, by ``widen_per_m`` (1) metre per metre beyond the
    margin, at most ``widen_max_m`` (30 m): it passes outside the others while the speed loop
    (at its minimum airspeed) lets the slot catch up, and slides back in as the overshoot
    shrinks (`widened_offset`). ``widen_per_m = 0`` turns this rule off.

    *From behind* it joins as before: the speed loop at the top airspeed, the carrot ahead.

    *In layers.* While far from its slot, a follower flies ``layer_m`` per priority rank
    above it (rank 1 for the first follower after the leader, 2 for the next...): two
    followers whose joining paths cross are then at least ``layer_m`` apart in height, and a
    follower racing in from behind passes above the ones already near their slots. The layer
    is whole beyond ``layer_far_m`` from the slot (horizontally) and fades linearly to nothing
    at ``layer_near_m`` (`layered_offset`); ``layer_m = 0`` turns this rule off.
    """

    ahead_margin_m: float = 5.0
    widen_per_m: float = 1.0
    widen_max_m: float = 30.0
    intercept_ratio: float = 0.0
    carrot_ahead: bool = True
    layer_m: float = 10.0
    layer_far_m: float = 300.0
    layer_near_m: float = 60.0
    name: str = "join"

    def __post_init__(self) -> None:
        values = (
            self.ahead_margin_m,
            self.widen_per_m,
            self.widen_max_m,
            self.intercept_ratio,
            self.layer_m,
            self.layer_near_m,
        )
        if min(values) < 0.0 or not all(math.isfinite(v) for v in (*values, self.layer_far_m)):
            raise ValueError(
                "JoinRules: ahead_margin_m, widen_per_m, widen_max_m, intercept_ratio, layer_m"
                " and layer_near_m must be finite and >= 0"
            )
        if not self.layer_far_m > self.layer_near_m:
            raise ValueError(
                f"JoinRules: layer_far_m ({self.layer_far_m}) must exceed layer_near_m"
                f" ({self.layer_near_m})"
            )


def slot_frame_yaw_rad(frontal: ScalarKinematics, frame: SlotFrame) -> float:
    """The yaw of the frontal UAV's level slot frame, rad: its course for `SlotFrame.COURSE`
    (its yaw below `MIN_COURSE_SPEED_MPS`), its yaw otherwise (`SlotFrame.BODY`: its level part)."""
    vl = frontal.vel_ned_mps
    if frame in _COURSE_FRAMES and math.hypot(vl[0], vl[1]) >= MIN_COURSE_SPEED_MPS:
        return math.atan2(vl[1], vl[0])
    return frontal.euler_rad[2]


def widened_offset(
    own_pos_ned_m: Vec3,
    frontal: ScalarKinematics,
    frame: SlotFrame,
    offset_frd_m: Vec3,
    rule: JoinRules,
) -> Vec3:
    """The slot offset with `JoinRules` applied (x forward, y right, z down, m).

    The follower's place along the frontal UAV's slot frame (`slot_frame_yaw_rad`) gives how
    far it is ahead of its slot, ``ahead = x_own − x_slot``; beyond the margin, ``|y|`` grows by
    ``min(widen_max, widen_per_m·(ahead − margin))`` (to the right for a slot on the axis).
    """
    ox, oy, oz = offset_frd_m
    if rule.widen_per_m <= 0.0:
        return offset_frd_m
    yaw = slot_frame_yaw_rad(frontal, frame)
    dn = own_pos_ned_m[0] - frontal.pos_ned_m[0]
    de = own_pos_ned_m[1] - frontal.pos_ned_m[1]
    ahead = dn * math.cos(yaw) + de * math.sin(yaw) - ox
    extra = min(rule.widen_max_m, rule.widen_per_m * (ahead - rule.ahead_margin_m))
    if extra <= 0.0:
        return offset_frd_m
    return (ox, oy + extra if oy >= 0.0 else oy - extra, oz)


def layered_offset(
    own_pos_ned_m: Vec3,
    frontal: ScalarKinematics,
    frame: SlotFrame,
    offset_frd_m: Vec3,
    rule: JoinRules,
    rank: float,
) -> Vec3:
    """The slot offset raised by the join layer of priority ``rank`` (`JoinRules`; a
    fraction of a rank for a layer partly given up, `guard.layer_share`): ``z``
    less ``rank·layer_m·w``, where ``w`` is 1 at ``layer_far_m`` or more from the slot
    (horizontally), 0 within ``layer_near_m``, linear between."""
    ox, oy, oz = offset_frd_m
    if rule.layer_m <= 0.0 or rank <= 0:
        return offset_frd_m
    yaw = slot_frame_yaw_rad(frontal, frame)
    c, s = math.cos(yaw), math.sin(yaw)
    slot_n = frontal.pos_ned_m[0] + ox * c - oy * s
    slot_e = frontal.pos_ned_m[1] + ox * s + oy * c
    d = math.hypot(own_pos_ned_m[0] - slot_n, own_pos_ned_m[1] - slot_e)
    w = min(1.0, max(0.0, (d - rule.layer_near_m) / (rule.layer_far_m - rule.layer_near_m)))
    return (ox, oy, oz - rank * rule.layer_m * w)


@dataclass(frozen=True)
class GuidanceConfig:
    """Everything one follower's guidance step needs besides the states.

    ``law``: the lateral law (default `PurePursuit`); ``slot_frame``: see `SlotFrame`;
    ``lead_time_s``: the carrot (2 s; use 0 with `SlotPid` for the paper's PID on the slot
    error, the carrot's along-track offset does not suit it in turns); ``speed_loop``,
    ``coordination``: the along-track and attitude channels.
    """

    law: GuidanceLaw = field(default_factory=PurePursuit)
    slot_frame: SlotFrame = SlotFrame.FORMATION
    lead_time_s: float = 2.0
    speed_loop: SpeedLoop = field(default_factory=SpeedLoop)
    coordination: AttitudeCoordination = field(default_factory=AttitudeCoordination)
    reference: ReferenceFilter = field(default_factory=ReferenceFilter)
    join: JoinRules = field(default_factory=JoinRules)
    guard: SeparationGuard = field(default_factory=SeparationGuard)


@dataclass(frozen=True)
class GuidanceState:
    """Memory of `guidance_step`: the law's, the speed loop's and the coordination filter's."""

    law: LawState
    speed: SpeedLoopState
    coordination: CoordinationState

    @staticmethod
    def zeros(batch_shape: tuple[int, ...] = ()) -> GuidanceState:
        return GuidanceState(
            law=LawState.zeros(batch_shape),
            speed=SpeedLoopState.zeros(batch_shape),
            coordination=CoordinationState.zeros(batch_shape),
        )


@dataclass(frozen=True)
class GuidanceOutput:
    """Result of one guidance step (leading axes as the inputs).

    ``accel_ned_mps2`` lateral/vertical command; ``airspeed_cmd_mps`` from the speed loop;
    ``slot_ned_m``, ``aim_ned_m`` the virtual leader and the carrot; ``slot_error_m`` the
    distance to the slot; ``along_error_m`` (+ behind); ``turn_rate_ff_radps`` the filtered
    frontal yaw rate for the bank feed-forward (+ right); ``euler_rate_cmd_radps`` the
    coordination command (zeros when coordination is off).
    """

    accel_ned_mps2: FloatArray
    airspeed_cmd_mps: FloatArray
    slot_ned_m: FloatArray
    aim_ned_m: FloatArray
    slot_error_m: FloatArray
    along_error_m: FloatArray
    turn_rate_ff_radps: FloatArray
    euler_rate_cmd_radps: FloatArray


def guidance_step(
    own: KinematicState,
    frontal: KinematicState,
    slot_offset_m: ArrayLike,
    config: GuidanceConfig,
    state: GuidanceState,
    dt_s: float,
) -> tuple[GuidanceOutput, GuidanceState]:
    """One follower guidance step of ``dt_s`` seconds: slot, carrot, law, speed, coordination.

    Works for one follower or a batch (``own``, ``frontal`` and ``slot_offset_m`` with the
    same leading axes); feed the output to `swarm_companion.control.SetpointController`.
    One follower with unbatched states takes the scalar path (same numbers, see the module
    docstring).
    """
    check_dt(dt_s)
    offset_arr = np.asarray(slot_offset_m, dtype=np.float64)
    if (
        own.pos_ned_m.ndim == 1
        and frontal.pos_ned_m.ndim == 1
        and offset_arr.shape == (3,)
        and np.shape(state.law.integral_m_s) == (3,)
        and np.shape(state.speed.integral_m_s) == ()
        and np.shape(state.coordination.frontal_euler_rate_radps) == (3,)
    ):
        return _guidance_step_single(own, frontal, offset_arr, config, state, dt_s)
    slot = virtual_leader_ned(frontal, slot_offset_m, config.slot_frame)
    slot_vel = slot_velocity_ned(frontal, slot_offset_m, config.slot_frame)
    along = along_track_error_m(own.pos_ned_m, slot, slot_vel)
    along_rate = along_track_rate_mps(own.vel_ned_mps, slot_vel)
    cross = cross_track_distance_m(own.pos_ned_m, slot, slot_vel)
    sh = np.hypot(slot_vel[..., 0], slot_vel[..., 1])
    lead = np.full(np.shape(sh), config.lead_time_s)
    if config.join.intercept_ratio > 0.0:
        moving = sh > EPS_SPEED_MPS
        lead = np.where(
            moving,
            np.maximum(lead, config.join.intercept_ratio * cross / np.where(moving, sh, 1.0)),
            lead,
        )
    if config.join.carrot_ahead:
        moving = sh > EPS_SPEED_MPS
        ahead = np.where(moving & (along < 0.0), -along, 0.0)
        lead = lead + ahead / np.where(moving, sh, 1.0)
    aim = slot + lead[..., None] * slot_vel
    accel, law_state = config.law.accel_ned(own, aim, frontal, dt_s, state.law)
    ff = config.speed_loop.feedforward_airspeed_mps(frontal, slot_vel, own)
    airspeed_cmd, speed_state = config.speed_loop.command(
        along, along_rate, ff, dt_s, state.speed, cross
    )
    rate_cmd, coord_state = config.coordination.command(own, frontal, dt_s, state.coordination)
    turn_rate_ff = coord_state.frontal_euler_rate_radps[..., 2]
    out = GuidanceOutput(
        accel_ned_mps2=accel,
        airspeed_cmd_mps=airspeed_cmd,
        slot_ned_m=slot,
        aim_ned_m=aim,
        slot_error_m=norm(slot - own.pos_ned_m),
        along_error_m=along,
        turn_rate_ff_radps=np.asarray(turn_rate_ff, dtype=np.float64),
        euler_rate_cmd_radps=rate_cmd,
    )
    return out, GuidanceState(law=law_state, speed=speed_state, coordination=coord_state)


# --------------------------------------------------------------------------- one follower, scalar
#
# The functions below restate the array code above for one vehicle with floats and the math
# module, step for step (same formulas, same thresholds, same order of the branches).


def euler_yaw_rate_radps(euler_rad: Vec3, omega_body_radps: Vec3) -> float:
    """The Euler yaw rate (rad/s) of attitude ``euler_rad`` (roll, pitch, yaw) turning at body
    rates ``omega_body_radps`` (Eq. 19)."""
    return _euler_rates_single(euler_rad[0], euler_rad[1], omega_body_radps)[2]


def _euler_rates_single(roll_rad: float, pitch_rad: float, omega: Vec3) -> Vec3:
    """Scalar `euler_rates_from_body_rates`."""
    theta = min(max(pitch_rad, -1.5690509), 1.5690509)
    p, q, r = omega
    sf, cf = math.sin(roll_rad), math.cos(roll_rad)
    tt, ct = math.tan(theta), math.cos(theta)
    return (p + q * sf * tt + r * cf * tt, q * cf - r * sf, (q * sf + r * cf) / ct)


def _wrap_pi_single(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def _speed_command_single(
    loop: SpeedLoop, err: float, rate: float, ff: float, dt_s: float, integral: float, cross: float
) -> tuple[float, float]:
    """Scalar `SpeedLoop.command`: (commanded airspeed m/s, next integral m·s)."""
    if not (math.isfinite(err) and math.isfinite(rate) and math.isfinite(ff)):
        raise ValueError(
            "SpeedLoop.command: along_error_m, along_rate_mps and the feed-forward must be finite"
        )
    lo, hi = loop.min_airspeed_mps, loop.max_airspeed_mps
    base = ff + loop.kp_per_s * err + loop.kd * rate
    if loop.brake_mps2 > 0.0 and err > 0.0:
        c_max = math.sqrt(2.0 * loop.brake_mps2 * err)
        base = min(base, ff + c_max + loop.kd * (c_max + rate))
    raw = base + loop.ki_per_s2 * integral
    pushing_out = (raw >= hi and err > 0.0) or (raw <= lo and err < 0.0)
    if not (pushing_out or abs(err) > loop.integral_zone_m):
        integral = integral + err * dt_s
    if loop.ki_per_s2 > 0.0:
        bound = (hi - lo) / loop.ki_per_s2
        integral = min(max(integral, -bound), bound)
    floor = lo + loop.cross_gain_per_s * max(cross - loop.cross_zone_m, 0.0)
    return min(max(base + loop.ki_per_s2 * integral, floor, lo), hi), integral


class ScalarGuidance(NamedTuple):
    """`GuidanceOutput` and the next `GuidanceState` of one follower, as floats (same names).

    The law's memory is not here: the float path serves memoryless laws (`PurePursuit`), or a
    caller-supplied law function that keeps its own.
    """

    accel_ned_mps2: Vec3
    airspeed_cmd_mps: float
    slot_ned_m: Vec3
    aim_ned_m: Vec3
    slot_error_m: float
    along_error_m: float
    turn_rate_ff_radps: float
    euler_rate_cmd_radps: Vec3
    speed_integral_m_s: float  # next `SpeedLoopState.integral_m_s`
    frontal_euler_rate_radps: Vec3  # next `CoordinationState.frontal_euler_rate_radps`


def follower_guidance_floats(
    own: ScalarKinematics,
    frontal: ScalarKinematics,
    slot_offset_m: Vec3,
    config: GuidanceConfig,
    speed_integral_m_s: float,
    frontal_euler_rate_radps: Vec3,
    dt_s: float,
    law_accel: Callable[[Vec3], Vec3] | None = None,
) -> ScalarGuidance:
    """`guidance_step` for one follower with floats (the same equations, in the same order).

    ``speed_integral_m_s`` and ``frontal_euler_rate_radps`` are the speed loop's and the
    coordination filter's memory (`GuidanceState`); ``law_accel`` maps the aim point (NED, m)
    to the law's acceleration (NED, m/s²); None means
    ``config.law`` is a `PurePursuit` and is evaluated here.
    """
    check_dt(dt_s)
    ox, oy, oz = slot_offset_m
    if not (math.isfinite(ox) and math.isfinite(oy) and math.isfinite(oz)):
        raise ValueError("slot_offset_m: every entry must be finite")
    lead = config.lead_time_s
    if not math.isfinite(lead) or lead < 0.0:
        raise ValueError(f"lead_time_s must be finite and >= 0, got {lead}")
    pl = frontal.pos_ned_m
    vl = frontal.vel_ned_mps
    roll_l, pitch_l, yaw_l = frontal.euler_rad
    omega_l = frontal.omega_body_radps

    # virtual leader (Eq. 12-14) and its velocity
    frame = config.slot_frame
    if frame is SlotFrame.BODY:
        r0, r1, r2 = unit_quat_to_dcm_rows(*frontal.q_body_to_ned)
        off_n = r0[0] * ox + r0[1] * oy + r0[2] * oz
        off_e = r1[0] * ox + r1[1] * oy + r1[2] * oz
        off_d = r2[0] * ox + r2[1] * oy + r2[2] * oz
    else:
        yaw = slot_frame_yaw_rad(frontal, frame)
        c, s_ = math.cos(yaw), math.sin(yaw)
        off_n, off_e, off_d = c * ox - s_ * oy, s_ * ox + c * oy, oz
    slot = (pl[0] + off_n, pl[1] + off_e, pl[2] + off_d)
    rate_l = (0.0, 0.0, 0.0) if omega_l is None else _euler_rates_single(roll_l, pitch_l, omega_l)
    yaw_rate = rate_l[2]
    sv = (vl[0] - yaw_rate * off_e, vl[1] + yaw_rate * off_n, vl[2])
    po = own.pos_ned_m
    vo = own.vel_ned_mps
    # the carrot: lead_time_s ahead, and at least intercept_ratio x the cross-track distance
    sh = math.sqrt(sv[0] * sv[0] + sv[1] * sv[1])
    dn, de = slot[0] - po[0], slot[1] - po[1]
    if sh > EPS_SPEED_MPS:
        along = (dn * sv[0] + de * sv[1]) / sh
        along_rate = ((sv[0] - vo[0]) * sv[0] + (sv[1] - vo[1]) * sv[1]) / sh
    else:
        along = along_rate = 0.0
    cross = math.sqrt(max(dn * dn + de * de - along * along, 0.0))
    ratio = config.join.intercept_ratio
    if ratio > 0.0 and sh > EPS_SPEED_MPS:
        lead = max(lead, ratio * cross / sh)
    if config.join.carrot_ahead and along < 0.0 and sh > EPS_SPEED_MPS:
        lead -= along / sh  # ahead of its slot: the carrot stays ahead of the follower
    aim = (slot[0] + lead * sv[0], slot[1] + lead * sv[1], slot[2] + lead * sv[2])

    # along-track channel
    if config.speed_loop.wind_feedforward:
        _, pitch_o, yaw_o = own.euler_rad
        va_h = own.airspeed_mps * math.cos(pitch_o)
        wn, we = vo[0] - va_h * math.cos(yaw_o), vo[1] - va_h * math.sin(yaw_o)
        ff = math.sqrt((sv[0] - wn) ** 2 + (sv[1] - we) ** 2 + sv[2] * sv[2])
    else:
        ff = frontal.airspeed_mps + (norm3(sv) - norm3(vl))
    airspeed_cmd, speed_integral = _speed_command_single(
        config.speed_loop, along, along_rate, ff, dt_s, speed_integral_m_s, cross
    )

    # lateral law
    if law_accel is None:
        law = config.law
        if type(law) is not PurePursuit:
            raise TypeError(f"follower_guidance_floats: {type(law).__name__} needs law_accel")
        accel = pure_pursuit_floats(po, vo, aim, law.gain_per_s)
    else:
        accel = law_accel(aim)

    # the frontal UAV's filtered Euler rates (the turn feed-forward) and the attitude
    # coordination of Eq. 17-22 when it is on
    coord = config.coordination
    alpha = 1.0 - math.exp(-dt_s / coord.rate_filter_tau_s)
    f0, f1, f2 = frontal_euler_rate_radps
    filt = (
        f0 + alpha * (rate_l[0] - f0),
        f1 + alpha * (rate_l[1] - f1),
        f2 + alpha * (rate_l[2] - f2),
    )
    turn_rate_ff = filt[2]
    if coord.enabled:
        roll_f, pitch_f, yaw_f = own.euler_rad
        rate_cmd = (
            filt[0] + _wrap_pi_single(roll_l - roll_f) / coord.tau_roll_s,
            filt[1] + (pitch_l - pitch_f) / coord.tau_pitch_s,
            filt[2] + _wrap_pi_single(yaw_l - yaw_f) / coord.tau_yaw_s,
        )
    else:
        rate_cmd = (0.0, 0.0, 0.0)

    d = (slot[0] - po[0], slot[1] - po[1], slot[2] - po[2])
    return ScalarGuidance(
        accel,
        airspeed_cmd,
        slot,
        aim,
        norm3(d),
        along,
        turn_rate_ff,
        rate_cmd,
        speed_integral,
        filt,
    )


def _guidance_step_single(
    own: KinematicState,
    frontal: KinematicState,
    offset_arr: FloatArray,
    config: GuidanceConfig,
    state: GuidanceState,
    dt_s: float,
) -> tuple[GuidanceOutput, GuidanceState]:
    ox, oy, oz = as_vec3(offset_arr, "slot_offset_m").tolist()
    law = config.law
    law_state = state.law
    law_accel: Callable[[Vec3], Vec3] | None = None
    if type(law) is not PurePursuit:

        def law_accel(aim: Vec3) -> Vec3:
            nonlocal law_state
            accel, law_state = law.accel_ned(own, np.array(aim), frontal, dt_s, state.law)
            a0, a1, a2 = np.asarray(accel, dtype=np.float64).tolist()
            return (a0, a1, a2)

    f0, f1, f2 = state.coordination.frontal_euler_rate_radps.tolist()
    g = follower_guidance_floats(
        scalar_of(own),
        scalar_of(frontal),
        (ox, oy, oz),
        config,
        float(state.speed.integral_m_s),
        (f0, f1, f2),
        dt_s,
        law_accel,
    )
    out = GuidanceOutput(
        accel_ned_mps2=np.array(g.accel_ned_mps2),
        airspeed_cmd_mps=np.array(g.airspeed_cmd_mps),
        slot_ned_m=np.array(g.slot_ned_m),
        aim_ned_m=np.array(g.aim_ned_m),
        slot_error_m=np.array(g.slot_error_m),
        along_error_m=np.array(g.along_error_m),
        turn_rate_ff_radps=np.array(g.turn_rate_ff_radps),
        euler_rate_cmd_radps=np.array(g.euler_rate_cmd_radps),
    )
    new_state = GuidanceState(
        law=law_state,
        speed=SpeedLoopState(integral_m_s=np.array(g.speed_integral_m_s)),
        coordination=CoordinationState(
            frontal_euler_rate_radps=np.array(g.frontal_euler_rate_radps)
        ),
    )
    return out, new_state
