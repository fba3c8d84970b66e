"""Lateral guidance laws: pure pursuit (paper Eq. 15) and the comparison laws of Tables 1-3.

Each law takes the own state and an aim point (normally the carrot of
`swarm_companion.guidance.aim_point_ned`) and returns a NED acceleration perpendicular to the
own velocity; the along-track channel belongs to the speed loop. They share one protocol,
`GuidanceLaw`, so PP, PN, NGL and PID are interchangeable and compared on the same runs, and
`make_law` builds one from its name and parameters (a formation file's ``[guidance]`` table).
Pure: no I/O, no clock, memory passed in and out as `LawState`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from swarm_companion.frames import FloatArray
from swarm_companion.kinematics import (
    EPS_RANGE_M,
    EPS_SIN,
    EPS_SPEED_MPS,
    KinematicState,
    Vec3,
    as_vec3,
    check_dt,
    dot,
    norm,
    norm3,
)

# --------------------------------------------------------------------------- pursuit helpers


def perp_direction(
    vel_hat: FloatArray, los_hat: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Unit direction perpendicular to V toward the LOS, |sin λ| and cos λ.

    When the LOS is (anti)parallel to V the direction is the right-hand horizontal normal of V
    (``down × V``), or north when V is vertical, so the sign never flips on round-off.
    """
    cos_l = dot(los_hat, vel_hat)
    perp = los_hat - cos_l[..., None] * vel_hat
    sin_l = norm(perp)
    down = np.array([0.0, 0.0, 1.0])
    right = np.cross(down, vel_hat)
    right_n = norm(right)
    north = np.array([1.0, 0.0, 0.0])
    right = np.where(
        (right_n > EPS_SIN)[..., None],
        right / np.where(right_n > EPS_SIN, right_n, 1.0)[..., None],
        north,
    )
    ok = sin_l > EPS_SIN
    direction = np.where(ok[..., None], perp / np.where(ok, sin_l, 1.0)[..., None], right)
    return direction, sin_l, cos_l


def los_and_speed(
    pos_ned_m: FloatArray, vel_ned_mps: FloatArray, target_ned_m: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    rel = target_ned_m - pos_ned_m
    rng = norm(rel)
    speed = norm(vel_ned_mps)
    los_hat = rel / np.where(rng > EPS_RANGE_M, rng, 1.0)[..., None]
    vel_hat = vel_ned_mps / np.where(speed > EPS_SPEED_MPS, speed, 1.0)[..., None]
    return rel, rng, speed, los_hat, vel_hat


def pure_pursuit_accel(
    pos_ned_m: ArrayLike,
    vel_ned_mps: ArrayLike,
    target_ned_m: ArrayLike,
    gain_per_s: float = 1.5,
) -> FloatArray:
    """Pure-pursuit acceleration ``accel_ned_mps2`` (..., 3), paper Eq. 15 with the sign fixed.

    ``a = N·|V|·sin(λ)·ê⊥`` where λ is the angle between the velocity V and the line of sight
    to the target, ê⊥ the unit vector perpendicular to V in the plane of V and the LOS,
    pointing toward the target, and N = ``gain_per_s`` (1/s). Eq. 15 as printed,
    ``N (R×V)×V / (|V||R|)``, equals ``-N|V| sin(λ) ê⊥`` (it turns V away from the target;
    docs/guidance.md); this is its negation, which turns V toward the target.

    The result is perpendicular to V: it turns, it cannot speed up (the speed loop does).
    Singular and rear-hemisphere cases, all finite and sign-stable:

    - zero range or zero speed: zero acceleration;
    - target in the rear hemisphere (λ > 90°): the full ``N·|V|`` toward the target, so the
      follower turns round at once instead of creeping away from an unstable equilibrium.
      The turn is made sideways, not through the vertical: in V's vertical plane the command
      is ``N·|V|·sin(ε − γ)`` along V's upward normal, with ε the line of sight's elevation
      and γ the flight-path angle (so the climb or descent steers V's slope to the sight
      line's, and no further), and the rest of ``N·|V|``, ``N·|V|·cos(ε − γ)``, goes along
      ``down × V`` to the target's side. Along ê⊥ itself, the rear hemisphere is unstable in
      the vertical: for a target behind, ê⊥ points down as soon as the nose drops, and more
      so the further it drops, a half loop (a follower 200 m from a slot 20 m below it,
      flying away from it, pitched down 25° and lost 67 m before it had turned round);
    - target exactly behind: the full ``N·|V|`` to the right (``down × V``), deterministically.
    """
    if not math.isfinite(gain_per_s) or gain_per_s < 0.0:
        raise ValueError(f"pure pursuit gain_per_s must be finite and >= 0, got {gain_per_s}")
    pos = as_vec3(pos_ned_m, "pos_ned_m")
    vel = as_vec3(vel_ned_mps, "vel_ned_mps")
    tgt = as_vec3(target_ned_m, "target_ned_m")
    _, rng, speed, los_hat, vel_hat = los_and_speed(pos, vel, tgt)
    direction, sin_l, cos_l = perp_direction(vel_hat, los_hat)
    front = gain_per_s * speed * sin_l
    accel = front[..., None] * direction
    # the rear hemisphere: sin(elevation - flight path) along V's upward normal, the rest of
    # N|V| sideways toward the target
    right = np.cross(np.array([0.0, 0.0, 1.0]), vel_hat)
    right_n = norm(right)
    level = right_n > EPS_SIN
    right = right / np.where(level, right_n, 1.0)[..., None]
    up = np.cross(right, vel_hat)
    los_h = np.hypot(los_hat[..., 0], los_hat[..., 1])
    # sin(elevation - flight path) = sin e cos g - cos e sin g, with cos g = |down x V|
    sin_climb = np.clip(-los_hat[..., 2] * right_n + los_h * vel_hat[..., 2], -1.0, 1.0)
    sign = np.where(dot(los_hat, right) < 0.0, -1.0, 1.0)
    lateral = sign * np.sqrt(1.0 - sin_climb**2)
    rear = gain_per_s * speed[..., None] * (sin_climb[..., None] * up + lateral[..., None] * right)
    full = gain_per_s * speed[..., None] * direction  # V vertical: no side to turn to
    accel = np.where((cos_l < 0.0)[..., None], np.where(level[..., None], rear, full), accel)
    live = (rng > EPS_RANGE_M) & (speed > EPS_SPEED_MPS)
    return np.asarray(np.where(live[..., None], accel, 0.0), dtype=np.float64)


# --------------------------------------------------------------------------- law protocol


@dataclass(frozen=True)
class LawState:
    """Memory of a guidance law between calls; memoryless laws pass it through unchanged.

    ``integral_m_s`` (..., 3): time integral of the NED position error, m·s (PID only).
    """

    integral_m_s: FloatArray

    @staticmethod
    def zeros(batch_shape: tuple[int, ...] = ()) -> LawState:
        """Fresh state for a batch of vehicles (``()`` for one)."""
        return LawState(integral_m_s=np.zeros((*batch_shape, 3)))


class GuidanceLaw(Protocol):
    """A lateral guidance law: own state and an aim point in, NED acceleration out.

    ``aim_ned_m`` is the point to fly to (normally the carrot of `aim_point_ned`); the
    frontal UAV's state gives the aim point's motion. The result is a command for the lateral
    and vertical channels (perpendicular to the own velocity); the along-track channel belongs
    to `SpeedLoop`. Memory travels in the returned `LawState`.
    """

    @property
    def name(self) -> str:
        """Short label for reports and tables ("PP", "PN", "NGL", "PID")."""
        ...

    def accel_ned(
        self,
        own: KinematicState,
        aim_ned_m: FloatArray,
        frontal: KinematicState,
        dt_s: float,
        state: LawState,
    ) -> tuple[FloatArray, LawState]:
        """Commanded ``accel_ned_mps2`` (..., 3) and the law's next state."""
        ...


def _perpendicular_part(accel: FloatArray, vel: FloatArray) -> FloatArray:
    speed = norm(vel)
    v_hat = vel / np.where(speed > EPS_SPEED_MPS, speed, 1.0)[..., None]
    along = dot(accel, v_hat)
    perp = accel - along[..., None] * v_hat
    return np.asarray(np.where((speed > EPS_SPEED_MPS)[..., None], perp, accel), np.float64)


@dataclass(frozen=True)
class PurePursuit:
    """Pure pursuit (paper Eq. 15, sign fixed): ``a = N·|V|·sin λ`` toward the aim point.

    Default ``gain_per_s`` N = 1.5 1/s. With a carrot ``T`` seconds ahead, the lateral error
    linearises to ``ψ'' + N ψ' + (N/T) ψ = 0``: ωn = √(N/T), ζ = √(N·T)/2; for T = 2 s that is
    ωn ≈ 0.87 rad/s, ζ ≈ 0.87, slow enough for a 0.4 s roll lag. Memoryless.
    """

    gain_per_s: float = 1.5
    name: str = "PP"

    def accel_ned(
        self,
        own: KinematicState,
        aim_ned_m: FloatArray,
        frontal: KinematicState,
        dt_s: float,
        state: LawState,
    ) -> tuple[FloatArray, LawState]:
        check_dt(dt_s)
        accel = pure_pursuit_accel(own.pos_ned_m, own.vel_ned_mps, aim_ned_m, self.gain_per_s)
        return accel, state


@dataclass(frozen=True)
class ProportionalNavigation:
    """Proportional navigation with a pursuit bias, for the paper's comparison tables.

    ``a = N'·(Ω × V) + K_pp·|V|·sin λ·ê⊥``, with the LOS rate ``Ω = (R × Ṙ)/|R|²`` from the
    relative position R = aim − own and relative velocity Ṙ = V_frontal − V (the aim point moves
    with the frontal UAV), N' = ``nav_gain`` (dimensionless, 3–5 is the classic range;
    default 3). Pure PN only nulls the LOS rate: a follower flying parallel to its slot at the
    same speed sees no LOS rate and would keep any offset, so a small pure-pursuit term
    ``pursuit_gain_per_s`` (default 0.5 1/s) is added to make it converge; set it to 0 for
    textbook PN. Memoryless; the ``Ω × V`` term is perpendicular to V by construction.
    """

    nav_gain: float = 3.0
    pursuit_gain_per_s: float = 0.5
    name: str = "PN"

    def accel_ned(
        self,
        own: KinematicState,
        aim_ned_m: FloatArray,
        frontal: KinematicState,
        dt_s: float,
        state: LawState,
    ) -> tuple[FloatArray, LawState]:
        check_dt(dt_s)
        aim = as_vec3(aim_ned_m, "aim_ned_m")
        rel = aim - own.pos_ned_m
        rel_vel = frontal.vel_ned_mps - own.vel_ned_mps
        rng2 = dot(rel, rel)
        omega = np.cross(rel, rel_vel) / np.where(rng2 > EPS_RANGE_M**2, rng2, 1.0)[..., None]
        omega = np.where((rng2 > EPS_RANGE_M**2)[..., None], omega, 0.0)
        pn = self.nav_gain * np.cross(omega, own.vel_ned_mps)
        pp = pure_pursuit_accel(own.pos_ned_m, own.vel_ned_mps, aim, self.pursuit_gain_per_s)
        return np.asarray(pn + pp, dtype=np.float64), state


@dataclass(frozen=True)
class NonlinearGuidance:
    """Nonlinear guidance logic of Park, Deyst & How (2004): ``a = 2·|V|²/L1 · sin η``.

    η is the angle between the velocity and the line to the reference point at distance L1;
    here the reference point is the aim point, so L1 is the range to it, floored at
    ``l1_min_m`` (default 20 m) to bound the gain near the point. With a carrot T seconds
    ahead (L1 = |V|·T) it is pure pursuit with N = 2/T, and the linearised loop has
    ζ = 0.707 and ωn = √2/T, the values Park et al. derive. Rear hemisphere and singular
    cases as in `pure_pursuit_accel`. Memoryless.
    """

    l1_min_m: float = 20.0
    name: str = "NGL"

    def accel_ned(
        self,
        own: KinematicState,
        aim_ned_m: FloatArray,
        frontal: KinematicState,
        dt_s: float,
        state: LawState,
    ) -> tuple[FloatArray, LawState]:
        check_dt(dt_s)
        aim = as_vec3(aim_ned_m, "aim_ned_m")
        _, rng, speed, _, _ = los_and_speed(own.pos_ned_m, own.vel_ned_mps, aim)
        # pure pursuit at unit gain (|a| = |V|·sin η, |V| behind) scaled to 2|V|²/L1·sin η
        pp = pure_pursuit_accel(own.pos_ned_m, own.vel_ned_mps, aim, 1.0)
        scale = 2.0 * speed / np.maximum(rng, self.l1_min_m)
        return np.asarray(pp * scale[..., None], dtype=np.float64), state


@dataclass(frozen=True)
class SlotPid:
    """PID on the NED position error to the aim point, projected perpendicular to V.

    ``a = Kp·e + Ki·∫e dt + Kd·ė`` with e = aim − own (m) and ė = V_frontal − V (m/s, the aim
    point moves with the frontal UAV, so no numerical differentiation). Defaults Kp 0.09 1/s²,
    Kd 0.42 1/s (a double integrator with ωn = 0.3 rad/s, ζ = 0.7) and Ki 0.005 1/s³; the
    integral is clamped to ±``integral_limit_m_s`` (default 200 m·s) per axis against windup.
    The along-velocity part is removed: that channel belongs to the speed loop.
    Pass the slot itself (no carrot) as the aim point for the paper's "PID on slot error".
    """

    kp_per_s2: float = 0.09
    ki_per_s3: float = 0.005
    kd_per_s: float = 0.42
    integral_limit_m_s: float = 200.0
    name: str = "PID"

    def accel_ned(
        self,
        own: KinematicState,
        aim_ned_m: FloatArray,
        frontal: KinematicState,
        dt_s: float,
        state: LawState,
    ) -> tuple[FloatArray, LawState]:
        check_dt(dt_s)
        aim = as_vec3(aim_ned_m, "aim_ned_m")
        err = aim - own.pos_ned_m
        err_rate = frontal.vel_ned_mps - own.vel_ned_mps
        lim = self.integral_limit_m_s
        integral = np.clip(state.integral_m_s + err * dt_s, -lim, lim)
        accel = self.kp_per_s2 * err + self.ki_per_s3 * integral + self.kd_per_s * err_rate
        return _perpendicular_part(accel, own.vel_ned_mps), replace(state, integral_m_s=integral)


def pure_pursuit_floats(pos: Vec3, vel: Vec3, tgt: Vec3, gain_per_s: float) -> Vec3:
    """Scalar `pure_pursuit_accel` (inputs already checked finite)."""
    if not math.isfinite(gain_per_s) or gain_per_s < 0.0:
        raise ValueError(f"pure pursuit gain_per_s must be finite and >= 0, got {gain_per_s}")
    rel = (tgt[0] - pos[0], tgt[1] - pos[1], tgt[2] - pos[2])
    rng = norm3(rel)
    speed = norm3(vel)
    if not (rng > EPS_RANGE_M and speed > EPS_SPEED_MPS):
        return (0.0, 0.0, 0.0)
    lx, ly, lz = rel[0] / rng, rel[1] / rng, rel[2] / rng
    vx, vy, vz = vel[0] / speed, vel[1] / speed, vel[2] / speed
    cos_l = lx * vx + ly * vy + lz * vz
    px, py, pz = lx - cos_l * vx, ly - cos_l * vy, lz - cos_l * vz
    sin_l = math.sqrt(px * px + py * py + pz * pz)
    # right = down x v_hat = (-v_e, v_n, 0); north when V is vertical
    right_n = math.sqrt(vy * vy + vx * vx)
    if cos_l < 0.0 and right_n > EPS_SIN:  # rear hemisphere: see `pure_pursuit_accel`
        rx, ry = -vy / right_n, vx / right_n
        # up = right x v_hat, V's upward normal in its vertical plane
        ux, uy, uz = ry * vz, -rx * vz, rx * vy - ry * vx
        # sin(elevation - flight path): sin e cos g - cos e sin g
        sin_c = min(1.0, max(-1.0, -lz * right_n + math.sqrt(lx * lx + ly * ly) * vz))
        lateral = math.sqrt(1.0 - sin_c * sin_c)
        if lx * rx + ly * ry < 0.0:
            lateral = -lateral
        k = gain_per_s * speed
        return (
            k * (sin_c * ux + lateral * rx),
            k * (sin_c * uy + lateral * ry),
            k * sin_c * uz,
        )
    if sin_l > EPS_SIN:
        d = (px / sin_l, py / sin_l, pz / sin_l)
    else:
        d = (-vy / right_n, vx / right_n, 0.0) if right_n > EPS_SIN else (1.0, 0.0, 0.0)
    mag = gain_per_s * speed * (1.0 if cos_l < 0.0 else sin_l)
    return (mag * d[0], mag * d[1], mag * d[2])


def _nonlinear_guidance_floats(pos: Vec3, vel: Vec3, tgt: Vec3, l1_min_m: float) -> Vec3:
    """Scalar `NonlinearGuidance.accel_ned`: PP's geometry with |a| = 2·|V|²/L1·sin η."""
    rel = (tgt[0] - pos[0], tgt[1] - pos[1], tgt[2] - pos[2])
    rng = norm3(rel)
    speed = norm3(vel)
    if not (rng > EPS_RANGE_M and speed > EPS_SPEED_MPS):
        return (0.0, 0.0, 0.0)
    # the direction and sin of pure pursuit at unit gain: |a_pp| = |V|·sin λ (1 behind)
    pp = pure_pursuit_floats(pos, vel, tgt, 1.0)
    scale = 2.0 * speed / max(rng, l1_min_m)  # (2|V|²/L1) / |V|
    return (pp[0] * scale, pp[1] * scale, pp[2] * scale)


def _proportional_navigation_floats(
    pos: Vec3, vel: Vec3, frontal_vel: Vec3, tgt: Vec3, nav_gain: float, pursuit_gain: float
) -> Vec3:
    """Scalar `ProportionalNavigation.accel_ned`: N'·(Ω × V) plus the pursuit bias."""
    rx, ry, rz = tgt[0] - pos[0], tgt[1] - pos[1], tgt[2] - pos[2]
    wx = wy = wz = 0.0
    rng2 = rx * rx + ry * ry + rz * rz
    if rng2 > EPS_RANGE_M**2:
        ux, uy, uz = frontal_vel[0] - vel[0], frontal_vel[1] - vel[1], frontal_vel[2] - vel[2]
        wx = (ry * uz - rz * uy) / rng2
        wy = (rz * ux - rx * uz) / rng2
        wz = (rx * uy - ry * ux) / rng2
    vx, vy, vz = vel
    pp = pure_pursuit_floats(pos, vel, tgt, pursuit_gain)
    return (
        nav_gain * (wy * vz - wz * vy) + pp[0],
        nav_gain * (wz * vx - wx * vz) + pp[1],
        nav_gain * (wx * vy - wy * vx) + pp[2],
    )


def _slot_pid_floats(
    law: SlotPid, pos: Vec3, vel: Vec3, frontal_vel: Vec3, tgt: Vec3, dt_s: float, integral: Vec3
) -> tuple[Vec3, Vec3]:
    """Scalar `SlotPid.accel_ned`: (acceleration, next integral)."""
    lim = law.integral_limit_m_s
    e = (tgt[0] - pos[0], tgt[1] - pos[1], tgt[2] - pos[2])
    i = tuple(min(max(integral[k] + e[k] * dt_s, -lim), lim) for k in range(3))
    a = [
        law.kp_per_s2 * e[k] + law.ki_per_s3 * i[k] + law.kd_per_s * (frontal_vel[k] - vel[k])
        for k in range(3)
    ]
    speed = norm3(vel)
    if speed > EPS_SPEED_MPS:
        along = (a[0] * vel[0] + a[1] * vel[1] + a[2] * vel[2]) / speed
        a = [a[k] - along * vel[k] / speed for k in range(3)]
    return (a[0], a[1], a[2]), (i[0], i[1], i[2])


FLOAT_LAWS = (PurePursuit, ProportionalNavigation, NonlinearGuidance, SlotPid)
"""The laws `law_accel_floats` evaluates with floats (the daemon's path)."""


def law_accel_floats(
    law: object,
    pos: Vec3,
    vel: Vec3,
    frontal_vel: Vec3,
    aim: Vec3,
    dt_s: float,
    integral: Vec3,
) -> tuple[Vec3, Vec3]:
    """Any of `FLOAT_LAWS` with floats: (acceleration NED m/s², next PID integral m·s; the
    integral passes through the memoryless laws unchanged). Same equations as ``accel_ned``."""
    if type(law) is PurePursuit:
        return pure_pursuit_floats(pos, vel, aim, law.gain_per_s), integral
    if type(law) is NonlinearGuidance:
        return _nonlinear_guidance_floats(pos, vel, aim, law.l1_min_m), integral
    if type(law) is ProportionalNavigation:
        a = _proportional_navigation_floats(
            pos, vel, frontal_vel, aim, law.nav_gain, law.pursuit_gain_per_s
        )
        return a, integral
    if type(law) is SlotPid:
        return _slot_pid_floats(law, pos, vel, frontal_vel, aim, dt_s, integral)
    raise TypeError(f"law_accel_floats: no float form of {type(law).__name__}")
