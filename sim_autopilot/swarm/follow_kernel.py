"""The followers' companion cycle compiled: the batch engine's fast path.

`swarm_companion.follow_batch.FollowerBatch` runs B followers' cycle on the companion's numpy
array API: a hundred array operations per cycle, whatever B, so at the batch sizes of a study
the interpreter's overhead, not the arithmetic, sets the pace. This kernel restates the same
cycle once more, one follower per loop iteration (numba, on both cores), formula for formula
as the daemon's float path writes it:

- the reference filter on the frontal UAV's velocity and its turn body rates
  (`reference.reference_step`), the leader's filter and `reference.on_leader_course` for a
  FORMATION-frame follower whose frontal UAV is not the leader;
- the join rules (`guidance.widened_offset`, `guidance.layered_offset`);
- `guidance.follower_guidance_floats` with any of the daemon's float laws
  (`laws.law_accel_floats`: pure pursuit, PN, NGL, PID);
- `control.SetpointController.step_floats` (throttle or airspeed mode).

It lives with the simulator (numba is the ``sim`` extra's, and the daemon needs none of it);
tests/test_follow_batch.py flies it against four `CompanionCore`s cycle by cycle, as it does
`FollowerBatch`. Other controllers use `FollowerBatch`.

Each follower has its own configuration row (`pack`, `P_COLS` wide), so the followers of one
batch may fly different laws and coefficients (the runs of `swarm-sim sensitivity`).

Layouts: a state row is `STATE_COLS` wide (pos 3, vel 3, q 4, omega 3, airspeed, euler 3); a
follower's memory `MEM_COLS` (v̂ 3, â 3, leader v̂ 3, leader â 3, started, leader on, speed
integral, frontal Euler-rate filter 3, bank, pitch, thrust, throttle integral, PID integral
3, the along-track error filtered for the speed priority, the measured pitch minus flight
path filtered); its output `OUT_COLS` (roll,
pitch, thrust (−1: none), body rates 3 (NaN: none), slot error, slot 3).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from swarm_companion.control import (
    ALPHA_MAX_RAD,
    ALPHA_MIN_RAD,
    TRIM_THROTTLE_TABLE,
    SetpointController,
    ThrustMode,
)
from swarm_companion.guidance import GuidanceConfig, SlotFrame
from swarm_companion.kinematics import EPS_RANGE_M, EPS_SIN, EPS_SPEED_MPS, MIN_COURSE_SPEED_MPS
from swarm_companion.laws import (
    FLOAT_LAWS,
    NonlinearGuidance,
    ProportionalNavigation,
    PurePursuit,
    SlotPid,
)
from swarm_companion.reference import MAX_SUBSTEP_S

from ..jit_cache import keep_fresh

STATE_COLS = 17
MEM_COLS = 27
OUT_COLS = 10
P_COLS = 53
LAW_PP, LAW_PN, LAW_NGL, LAW_PID = 0.0, 1.0, 2.0, 3.0
_FRAMES = {SlotFrame.BODY: 0.0, SlotFrame.HEADING: 1.0, SlotFrame.COURSE: 2.0}
_FRAMES[SlotFrame.FORMATION] = 3.0
_TRIM_V = np.array([p[0] for p in TRIM_THROTTLE_TABLE])
_TRIM_T = np.array([p[1] for p in TRIM_THROTTLE_TABLE])


def supports(guidance: GuidanceConfig, controller: SetpointController) -> bool:
    """Whether this kernel flies ``guidance`` with ``controller`` (one of the float laws, the
    stock controller class)."""
    return type(guidance.law) in FLOAT_LAWS and type(controller) is SetpointController


def _law_row(law: object) -> tuple[float, float, float, float, float]:
    """(kind, a, b, c, d): the law and its coefficients as `follow_step` reads them."""
    if type(law) is PurePursuit:
        return LAW_PP, law.gain_per_s, 0.0, 0.0, 0.0
    if type(law) is ProportionalNavigation:
        return LAW_PN, law.nav_gain, law.pursuit_gain_per_s, 0.0, 0.0
    if type(law) is NonlinearGuidance:
        return LAW_NGL, law.l1_min_m, 0.0, 0.0, 0.0
    if type(law) is SlotPid:
        return LAW_PID, law.kp_per_s2, law.ki_per_s3, law.kd_per_s, law.integral_limit_m_s
    raise TypeError(f"follow_kernel: no compiled form of {type(law).__name__}")


def pack(guidance: GuidanceConfig, controller: SetpointController) -> np.ndarray:
    """The configuration as the kernel reads it, one row of `P_COLS` (the order below; the
    law's kind and coefficients at 26 and 45-48, the speed priority's distance and time
    constant at 49-50, the measured angle's filter time constant at 51, the second row's
    velocity from the leader (`ReferenceFilter.leader_velocity`) at 52)."""
    g, c = guidance, controller
    sl, co, j, lim, gn = g.speed_loop, g.coordination, g.join, c.limits, c.gains
    kind, la, lb, lc, ld = _law_row(g.law)
    if not (math.isfinite(g.lead_time_s) and g.lead_time_s >= 0.0):
        raise ValueError(f"lead_time_s must be finite and >= 0, got {g.lead_time_s}")
    pursuit = la if kind == LAW_PP else lb if kind == LAW_PN else 1.0
    if not (math.isfinite(pursuit) and pursuit >= 0.0):  # `laws.pure_pursuit_floats`
        raise ValueError(f"pure pursuit gain_per_s must be finite and >= 0, got {pursuit}")
    return np.array(
        [
            g.reference.bandwidth_radps,
            _FRAMES[g.slot_frame],
            g.lead_time_s,
            j.ahead_margin_m,
            j.widen_per_m,
            j.widen_max_m,
            j.intercept_ratio,
            float(j.carrot_ahead),
            j.layer_m,
            j.layer_far_m,
            j.layer_near_m,
            sl.kp_per_s,
            sl.kd,
            sl.ki_per_s2,
            sl.integral_zone_m,
            sl.min_airspeed_mps,
            sl.max_airspeed_mps,
            sl.cross_gain_per_s,
            sl.cross_zone_m,
            float(sl.wind_feedforward),
            sl.brake_mps2,
            co.tau_roll_s,
            co.tau_pitch_s,
            co.tau_yaw_s,
            co.rate_filter_tau_s,
            float(co.enabled),
            la,
            lim.bank_max_rad,
            lim.bank_rate_max_radps,
            lim.pitch_min_rad,
            lim.pitch_max_rad,
            lim.pitch_rate_max_radps,
            lim.thrust_min,
            lim.thrust_max,
            lim.thrust_rate_max_per_s,
            gn.kp_per_mps,
            gn.ki_per_m,
            gn.integral_authority,
            gn.climb_ff_per_rad,
            gn.energy_trade_rad_per_mps,
            gn.energy_trade_margin_mps,
            gn.energy_trade_max_rad,
            gn.flight_path_tau_s,
            gn.g_mps2,
            float(c.thrust_mode is ThrustMode.THROTTLE),
            kind,
            lb,
            lc,
            ld,
            gn.speed_priority_ahead_m,
            gn.speed_priority_tau_s,
            gn.alpha_filter_tau_s,
            float(g.reference.leader_velocity),
        ]
    )


@numba.njit(cache=True)
def _trim(v: float, xs: np.ndarray, ys: np.ndarray) -> float:
    if v <= xs[0]:
        return ys[0]
    for k in range(1, xs.shape[0]):
        if v <= xs[k]:
            if v == xs[k]:
                return ys[k]
            return ys[k - 1] + (ys[k] - ys[k - 1]) / (xs[k] - xs[k - 1]) * (v - xs[k - 1])
    return ys[-1]


@numba.njit(cache=True)
def _rate_limit(previous: float, target: float, rate: float, dt: float) -> float:
    step = rate * dt
    return previous + min(max(target - previous, -step), step)


@numba.njit(cache=True)
def _turn_rates(roll: float, pitch: float, course_rate: float) -> tuple[float, float, float]:
    cp = math.cos(pitch)
    return (
        -math.sin(pitch) * course_rate,
        math.sin(roll) * cp * course_rate,
        math.cos(roll) * cp * course_rate,
    )


@numba.njit(cache=True)
def _course_rate(v0: float, v1: float, a0: float, a1: float) -> float:
    vh2 = v0 * v0 + v1 * v1
    return (v0 * a1 - v1 * a0) / vh2 if vh2 > MIN_COURSE_SPEED_MPS**2 else 0.0


@numba.njit(cache=True)
def _filter(m: np.ndarray, col: int, v0: float, v1: float, v2: float, fresh: bool, w: float,
            dt: float) -> None:  # fmt: skip
    """`reference.reference_step`'s filter on memory columns col..col+5 (v̂, â) in place."""
    if fresh:
        m[col], m[col + 1], m[col + 2] = v0, v1, v2
        m[col + 3] = m[col + 4] = m[col + 5] = 0.0
        return
    k1, k2 = 2.0 * w, w * w
    n = max(1, math.ceil(dt / MAX_SUBSTEP_S - 1e-9))
    h = dt / n
    x0, x1, x2 = m[col], m[col + 1], m[col + 2]
    a0, a1, a2 = m[col + 3], m[col + 4], m[col + 5]
    for _ in range(n):
        r0, r1, r2 = v0 - x0, v1 - x1, v2 - x2
        x0 += h * (a0 + k1 * r0)
        x1 += h * (a1 + k1 * r1)
        x2 += h * (a2 + k1 * r2)
        a0 += h * k2 * r0
        a1 += h * k2 * r1
        a2 += h * k2 * r2
    m[col], m[col + 1], m[col + 2] = x0, x1, x2
    m[col + 3], m[col + 4], m[col + 5] = a0, a1, a2


@numba.njit(cache=True)
def _frame_yaw(frame: float, v0: float, v1: float, yaw: float) -> float:
    if frame >= 2.0 and math.hypot(v0, v1) >= MIN_COURSE_SPEED_MPS:
        return math.atan2(v1, v0)
    return yaw


@numba.njit(cache=True)
def _pursuit(r0: float, r1: float, r2: float, v0: float, v1: float, v2: float,
             gain: float) -> tuple[float, float, float]:  # fmt: skip
    """`laws.pure_pursuit_floats` on the line of sight r and velocity v."""
    rng = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    speed = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if not (rng > EPS_RANGE_M and speed > EPS_SPEED_MPS):
        return 0.0, 0.0, 0.0
    lx, ly, lz = r0 / rng, r1 / rng, r2 / rng
    vx, vy, vz = v0 / speed, v1 / speed, v2 / speed
    cos_l = lx * vx + ly * vy + lz * vz
    px, py, pz = lx - cos_l * vx, ly - cos_l * vy, lz - cos_l * vz
    sin_l = math.sqrt(px * px + py * py + pz * pz)
    right_n = math.sqrt(vy * vy + vx * vx)
    if cos_l < 0.0 and right_n > EPS_SIN:  # the rear hemisphere: sideways, as the float law
        rx, ry = -vy / right_n, vx / right_n
        ux, uy, uz = ry * vz, -rx * vz, rx * vy - ry * vx
        sin_c = min(1.0, max(-1.0, -lz * right_n + math.sqrt(lx * lx + ly * ly) * vz))
        lateral = math.sqrt(1.0 - sin_c * sin_c)
        if lx * rx + ly * ry < 0.0:
            lateral = -lateral
        k = gain * speed
        return (k * (sin_c * ux + lateral * rx), k * (sin_c * uy + lateral * ry),
                k * sin_c * uz)  # fmt: skip
    if sin_l > EPS_SIN:
        d0, d1, d2 = px / sin_l, py / sin_l, pz / sin_l
    else:
        if right_n > EPS_SIN:
            d0, d1, d2 = -vy / right_n, vx / right_n, 0.0
        else:
            d0, d1, d2 = 1.0, 0.0, 0.0
    mag = gain * speed * (1.0 if cos_l < 0.0 else sin_l)
    return mag * d0, mag * d1, mag * d2


@numba.njit(cache=True, parallel=True)
def follow_step(
    params: np.ndarray,
    own: np.ndarray,
    frontal: np.ndarray,
    leader: np.ndarray,
    offset: np.ndarray,
    rank: np.ndarray,
    far: np.ndarray,
    active: np.ndarray,
    leader_ok: np.ndarray,
    place: np.ndarray,
    dt: float,
    mem: np.ndarray,
    out: np.ndarray,
) -> None:
    """One companion cycle of ``dt`` for every follower (rows): ``out`` written, ``mem``
    advanced where ``active`` (module docstring for the layouts; ``params`` (B, `P_COLS`),
    a `pack` row per follower; ``place`` (B, 3) each frontal UAV's place in the leader's frame,
    read when row column 52 is on)."""
    work = np.empty_like(mem)  # each follower's memory as this cycle leaves it
    for i in numba.prange(own.shape[0]):
        p = params[i]
        m = work[i]
        m[:] = mem[i]
        o, f, ld = own[i], frontal[i], leader[i]
        fresh = m[12] == 0.0
        w_ref, frame = p[0], p[1]
        roll_l, pitch_l, yaw_l = f[14], f[15], f[16]
        # the frontal UAV as guidance uses it: filtered velocity, turn rates of its course
        fv0, fv1, fv2 = f[3], f[4], f[5]
        fo0, fo1, fo2 = f[10], f[11], f[12]
        if w_ref > 0.0:
            _filter(m, 0, f[3], f[4], f[5], fresh, w_ref, dt)
            fv0, fv1, fv2 = m[0], m[1], m[2]
            fo0, fo1, fo2 = _turn_rates(roll_l, pitch_l, _course_rate(m[0], m[1], m[3], m[4]))
        use_leader = far[i] and frame == 3.0 and leader_ok[i]
        if use_leader:
            if w_ref > 0.0:
                _filter(m, 6, ld[3], ld[4], ld[5], m[13] == 0.0, w_ref, dt)
            else:  # raw velocity, the turn from the leader's yaw rate (a = r x v)
                th = min(max(ld[15], -1.5690509), 1.5690509)
                r = (ld[11] * math.sin(ld[14]) + ld[12] * math.cos(ld[14])) / math.cos(th)
                m[6], m[7], m[8] = ld[3], ld[4], ld[5]
                m[9], m[10], m[11] = -r * ld[4], r * ld[3], 0.0
            vh = math.hypot(m[6], m[7])
            if vh >= MIN_COURSE_SPEED_MPS:
                un, ue = m[6] / vh, m[7] / vh
                rate = _course_rate(m[6], m[7], m[9], m[10])
                if p[52] > 0.0:  # the velocity of the frontal's place in the V
                    along_l = vh - rate * place[i, 1]
                    fv2 = m[8]
                else:
                    along_l = fv0 * un + fv1 * ue
                fv0, fv1 = along_l * un, along_l * ue
                fo0, fo1, fo2 = _turn_rates(roll_l, pitch_l, rate)
        m[13] = 1.0 if use_leader else 0.0
        # the join rules on the slot offset
        ox, oy, oz = offset[i, 0], offset[i, 1], offset[i, 2]
        po0, po1, po2 = o[0], o[1], o[2]
        pl0, pl1, pl2 = f[0], f[1], f[2]
        yaw = _frame_yaw(frame, fv0, fv1, yaw_l)
        if p[4] > 0.0:
            ahead = (po0 - pl0) * math.cos(yaw) + (po1 - pl1) * math.sin(yaw) - ox
            extra = min(p[5], p[4] * (ahead - p[3]))
            if extra > 0.0:
                oy = oy + extra if oy >= 0.0 else oy - extra
        if p[8] > 0.0 and rank[i] > 0:
            c, s_ = math.cos(yaw), math.sin(yaw)
            sn = pl0 + ox * c - oy * s_
            se = pl1 + ox * s_ + oy * c
            d = math.hypot(po0 - sn, po1 - se)
            wl = min(1.0, max(0.0, (d - p[10]) / (p[9] - p[10])))
            oz = oz - rank[i] * p[8] * wl
        # the virtual leader (Eq. 12-14), its velocity, the carrot
        if frame == 0.0:
            qw, qx, qy, qz = f[6], f[7], f[8], f[9]
            off_n = (1 - 2 * (qy * qy + qz * qz)) * ox + 2 * (qx * qy - qw * qz) * oy
            off_n += 2 * (qx * qz + qw * qy) * oz
            off_e = 2 * (qx * qy + qw * qz) * ox + (1 - 2 * (qx * qx + qz * qz)) * oy
            off_e += 2 * (qy * qz - qw * qx) * oz
            off_d = 2 * (qx * qz - qw * qy) * ox + 2 * (qy * qz + qw * qx) * oy
            off_d += (1 - 2 * (qx * qx + qy * qy)) * oz
        else:
            c, s_ = math.cos(yaw), math.sin(yaw)
            off_n, off_e, off_d = c * ox - s_ * oy, s_ * ox + c * oy, oz
        sl0, sl1, sl2 = pl0 + off_n, pl1 + off_e, pl2 + off_d
        th = min(max(pitch_l, -1.5690509), 1.5690509)
        sf, cf = math.sin(roll_l), math.cos(roll_l)
        tt, ct = math.tan(th), math.cos(th)
        rl0 = fo0 + fo1 * sf * tt + fo2 * cf * tt
        rl1 = fo1 * cf - fo2 * sf
        rl2 = (fo1 * sf + fo2 * cf) / ct
        sv0, sv1, sv2 = fv0 - rl2 * off_e, fv1 + rl2 * off_n, fv2
        vo0, vo1, vo2 = o[3], o[4], o[5]
        sh = math.sqrt(sv0 * sv0 + sv1 * sv1)
        dn, de = sl0 - po0, sl1 - po1
        if sh > EPS_SPEED_MPS:
            along = (dn * sv0 + de * sv1) / sh
            along_rate = ((sv0 - vo0) * sv0 + (sv1 - vo1) * sv1) / sh
        else:
            along = along_rate = 0.0
        cross = math.sqrt(max(dn * dn + de * de - along * along, 0.0))
        lead = p[2]
        if p[6] > 0.0 and sh > EPS_SPEED_MPS:
            lead = max(lead, p[6] * cross / sh)
        if p[7] > 0.0 and along < 0.0 and sh > EPS_SPEED_MPS:
            lead -= along / sh
        am0, am1, am2 = sl0 + lead * sv0, sl1 + lead * sv1, sl2 + lead * sv2
        # the along-track channel: the speed loop
        roll_o, pitch_o, yaw_o = o[14], o[15], o[16]
        if p[19] > 0.0:
            va_h = o[13] * math.cos(pitch_o)
            wn, we = vo0 - va_h * math.cos(yaw_o), vo1 - va_h * math.sin(yaw_o)
            ff = math.sqrt((sv0 - wn) ** 2 + (sv1 - we) ** 2 + sv2 * sv2)
        else:
            nsv = math.sqrt(sv0 * sv0 + sv1 * sv1 + sv2 * sv2)
            ff = f[13] + (nsv - math.sqrt(fv0 * fv0 + fv1 * fv1 + fv2 * fv2))
        s_int = m[14]
        lo, hi = p[15], p[16]
        base = ff + p[11] * along + p[12] * along_rate
        if p[20] > 0.0 and along > 0.0:
            c_max = math.sqrt(2.0 * p[20] * along)
            base = min(base, ff + c_max + p[12] * (c_max + along_rate))
        raw = base + p[13] * s_int
        pushing = (raw >= hi and along > 0.0) or (raw <= lo and along < 0.0)
        if not (pushing or abs(along) > p[14]):
            s_int = s_int + along * dt
        if p[13] > 0.0:
            bound = (hi - lo) / p[13]
            s_int = min(max(s_int, -bound), bound)
        floor = lo + p[17] * max(cross - p[18], 0.0)
        v_cmd = min(max(base + p[13] * s_int, floor, lo), hi)
        # the lateral law on the carrot (`laws.law_accel_floats`)
        kind = p[45]
        speed = math.sqrt(vo0 * vo0 + vo1 * vo1 + vo2 * vo2)
        r0, r1, r2 = am0 - po0, am1 - po1, am2 - po2
        i0, i1, i2 = m[22], m[23], m[24]
        if kind == LAW_PID:
            lim_i = p[48]
            i0 = min(max(i0 + r0 * dt, -lim_i), lim_i)
            i1 = min(max(i1 + r1 * dt, -lim_i), lim_i)
            i2 = min(max(i2 + r2 * dt, -lim_i), lim_i)
            a0 = p[26] * r0 + p[46] * i0 + p[47] * (fv0 - vo0)
            a1 = p[26] * r1 + p[46] * i1 + p[47] * (fv1 - vo1)
            a2 = p[26] * r2 + p[46] * i2 + p[47] * (fv2 - vo2)
            if speed > EPS_SPEED_MPS:
                al = (a0 * vo0 + a1 * vo1 + a2 * vo2) / speed
                a0 -= al * vo0 / speed
                a1 -= al * vo1 / speed
                a2 -= al * vo2 / speed
        else:
            if kind == LAW_PP:
                gain = p[26]
            elif kind == LAW_PN:
                gain = p[46]
            else:
                gain = 1.0
            a0, a1, a2 = _pursuit(r0, r1, r2, vo0, vo1, vo2, gain)
            if kind == LAW_NGL:
                rng = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
                if rng > EPS_RANGE_M and speed > EPS_SPEED_MPS:
                    scale = 2.0 * speed / max(rng, p[26])
                    a0, a1, a2 = a0 * scale, a1 * scale, a2 * scale
            elif kind == LAW_PN:
                rng2 = r0 * r0 + r1 * r1 + r2 * r2
                w0 = w1 = w2 = 0.0
                if rng2 > EPS_RANGE_M**2:
                    u0, u1, u2 = fv0 - vo0, fv1 - vo1, fv2 - vo2
                    w0 = (r1 * u2 - r2 * u1) / rng2
                    w1 = (r2 * u0 - r0 * u2) / rng2
                    w2 = (r0 * u1 - r1 * u0) / rng2
                nav = p[26]
                a0 += nav * (w1 * vo2 - w2 * vo1)
                a1 += nav * (w2 * vo0 - w0 * vo2)
                a2 += nav * (w0 * vo1 - w1 * vo0)
        # the frontal UAV's filtered Euler rates, the coordination command
        alpha = 1.0 - math.exp(-dt / p[24])
        if fresh:
            m[15] = m[16] = m[17] = 0.0
        fl0 = m[15] + alpha * (rl0 - m[15])
        fl1 = m[16] + alpha * (rl1 - m[16])
        fl2 = m[17] + alpha * (rl2 - m[17])
        coord = p[25] > 0.0
        if coord:
            d_phi = fl0 + ((roll_l - roll_o + math.pi) % (2.0 * math.pi) - math.pi) / p[21]
            d_theta = fl1 + (pitch_l - pitch_o) / p[22]
            d_psi = fl2 + ((yaw_l - yaw_o + math.pi) % (2.0 * math.pi) - math.pi) / p[23]
        # the setpoint (`SetpointController.step_floats`)
        v_h = math.hypot(vo0, vo1)
        gamma_own = math.atan2(-vo2, v_h)
        alpha_f = pitch_o - gamma_own
        if fresh:
            bank0, pitch0 = roll_o, pitch_o
            thrust0, t_int = _trim(o[13], _TRIM_V, _TRIM_T), 0.0
            ahead_f = along
        else:
            bank0, pitch0, thrust0, t_int = m[18], m[19], m[20], m[21]
            ahead_f = m[25] + (along - m[25]) * min(dt / p[50], 1.0)
            if p[51] > 0.0:
                alpha_f = m[26] + (alpha_f - m[26]) * min(dt / p[51], 1.0)
        if v_h > EPS_SPEED_MPS:
            a_lat = a0 * (-vo1 / v_h) + a1 * (vo0 / v_h)
        else:
            a_lat = a1
        a_lat += v_h * fl2
        b_max = p[27]
        bank_t = min(max(math.atan2(a_lat, p[43]), -b_max), b_max)
        bank = min(max(_rate_limit(bank0, bank_t, p[28], dt), -b_max), b_max)
        gamma_r = math.atan2(-fv2, math.hypot(fv0, fv1))
        alpha_a = min(max(alpha_f, ALPHA_MIN_RAD), ALPHA_MAX_RAD)
        dgamma = -a2 * p[42] / speed if speed > EPS_SPEED_MPS else 0.0
        gamma_cmd = gamma_r + dgamma
        trade = 0.0
        thrust = thrust0
        thrust_out = -1.0
        if p[44] > 0.0:
            err = v_cmd - o[13]
            base_t = _trim(v_cmd, _TRIM_V, _TRIM_T) + p[35] * err + p[38] * gamma_cmd
            raw_t = base_t + p[36] * t_int
            excess = -err - p[40]
            if raw_t <= p[32] and excess > 0.0:
                trade = min(p[39] * excess, p[41])
                if ahead_f < -p[49] and dgamma < 0.0:  # overshot and trading: no descent
                    trade -= dgamma
            pushing_t = (raw_t >= p[33] and err > 0.0) or (raw_t <= p[32] and err < 0.0)
            if not pushing_t:
                t_int = t_int + err * dt
            if p[36] > 0.0:
                bound_t = p[37] / p[36]
                t_int = min(max(t_int, -bound_t), bound_t)
            target = min(max(base_t + p[36] * t_int, p[32]), p[33])
            thrust = min(max(_rate_limit(thrust, target, p[34], dt), p[32]), p[33])
            thrust_out = thrust
        pitch_t = min(max(gamma_cmd + alpha_a + trade, p[29]), p[30])
        pitch_cmd = min(max(_rate_limit(pitch0, pitch_t, p[31], dt), p[29]), p[30])
        out[i, 0], out[i, 1], out[i, 2] = bank, pitch_cmd, thrust_out
        if coord:
            sb, cb = math.sin(bank), math.cos(bank)
            sp_, cp_ = math.sin(pitch_cmd), math.cos(pitch_cmd)
            out[i, 3] = d_phi - d_psi * sp_
            out[i, 4] = d_theta * cb + d_psi * sb * cp_
            out[i, 5] = -d_theta * sb + d_psi * cb * cp_
        else:
            out[i, 3] = out[i, 4] = out[i, 5] = np.nan
        e0, e1, e2 = sl0 - po0, sl1 - po1, sl2 - po2
        out[i, 6] = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        out[i, 7], out[i, 8], out[i, 9] = sl0, sl1, sl2
        if active[i]:
            m[12] = 1.0
            m[14] = s_int
            m[15], m[16], m[17] = fl0, fl1, fl2
            m[18], m[19], m[20], m[21] = bank, pitch_cmd, thrust, t_int
            m[22], m[23], m[24] = i0, i1, i2
            m[25] = ahead_f
            m[26] = alpha_f
            mem[i, :] = m


keep_fresh(globals())  # `jit_cache`: recompile when a source this module imports changed
