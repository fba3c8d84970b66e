"""The autopilot: successive loop closure designed from the trim model, compiled over arrays.

Structure (Beard & McLain ch. 6 and 10), inner to outer:
  roll -> aileron (PID, roll-rate feed-forward), pitch -> elevator (PID with the trim elevator
  as feed-forward), yaw damper (washed-out yaw rate) + sideslip -> rudder, airspeed -> throttle
  (PI with the trim throttle as feed-forward); course -> bank (PI plus turn feed-forward),
  altitude -> pitch (PI on a reference ramped at the commanded climb rate, flight-path
  feed-forward); straight-line and orbit path following produce the course command.

Gains come from the transfer-function coefficients at trim (`design`), with the bandwidth
separation of the book (roll ωn 10, course ωn = roll/20, pitch ωn 15, altitude ωn = pitch/30,
airspeed ωn 1.5 ζ 2); `design(...).as_params()` gives the ParamStore defaults.

Everything the loop needs per vehicle lives in arrays with a leading vehicle dimension:
`cmd` (what the mode logic asks for), `path` (the path to follow), `ap` (integrators, filters,
ramped references); one `fleet_step` advances N aircraft: navigation, control, actuators, RK4.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from .aerosonde import DEFAULT, IDX, AerosondeParams
from .dynamics import (
    AUX_BETA,
    AUX_VA,
    E0,
    E1,
    E2,
    E3,
    PD,
    PE,
    PN,
    P,
    Q,
    R,
    U,
    V,
    W,
    actuate,
    rk4_one,
)
from .jit_cache import keep_fresh
from .params import ParamStore
from .rotation import quat_to_euler
from .trim import compute_trim

# ---- cmd: what the mode logic asks of the loops -------------------------------------------
N_CMD = 12
(
    C_KIND,  # 0 = attitude (roll/pitch[/thrust] given), 1 = navigation (course/alt/airspeed)
    C_ROLL,  # rad
    C_PITCH,  # rad
    C_THRUST,  # 0..1, or < 0: airspeed loop decides
    C_ROLL_RATE,  # rad/s feed-forward
    C_PITCH_RATE,  # rad/s feed-forward
    C_COURSE,  # rad, used when path kind is 0
    C_ALT,  # m above home (up)
    C_AIRSPEED,  # m/s
    C_RATE_MODE,  # 1: roll/pitch are integrated from the rate commands (attitude ignored)
    C_BANK_LIMIT,  # rad, per-mode bank limit
    C_SPARE,
) = range(N_CMD)
KIND_ATTITUDE = 0.0
KIND_NAV = 1.0

# ---- path: the geometric path of the navigation loop ----------------------------------------
N_PATH = 8
PA_KIND, PA_N, PA_E, PA_QN, PA_QE, PA_RHO, PA_DIR, PA_SPARE = range(N_PATH)
PATH_NONE = 0.0  # hold C_COURSE
PATH_LINE = 1.0  # through (PA_N, PA_E) along unit (PA_QN, PA_QE)
PATH_ORBIT = 2.0  # centre (PA_N, PA_E), radius PA_RHO, PA_DIR +1 clockwise / -1 counter-clockwise

# ---- ap: controller memory -------------------------------------------------------------------
N_AP = 12
(
    S_INT_ROLL,
    S_INT_PITCH,
    S_INT_SPEED,
    S_INT_COURSE,
    S_INT_ALT,
    S_YAW_LP,
    S_ALT_REF,
    S_ROLL_REF,
    S_PITCH_REF,
    S_COURSE_CMD,  # outputs kept for telemetry/tests
    S_ALT_RATE,
    S_INIT,
) = range(N_AP)

# ---- gains vector ----------------------------------------------------------------------------
GAIN_NAMES: tuple[str, ...] = (
    "RLL_KP",
    "RLL_KD",
    "RLL_KI",
    "PTCH_KP",
    "PTCH_KD",
    "PTCH_KI",
    "YAW_DAMP",
    "YAW_DAMP_P",
    "SLIP_KP",
    "THR_KP",
    "THR_KI",
    "CRS_KP",
    "CRS_KI",
    "ALT_KP",
    "ALT_KI",
    "LIM_ROLL_DEG",
    "LIM_PITCH_MAX",
    "LIM_PITCH_MIN",
    "ROLL_RATE_MAX",
    "THR_MIN",
    "THR_MAX",
    "ARSPD_MIN",
    "ARSPD_MAX",
    "CLIMB_RATE_MPS",
    "NAV_CHI_INF_DEG",
    "NAV_K_PATH",
    "NAV_K_ORBIT",
)
_GI = {n: i for i, n in enumerate(GAIN_NAMES)}
G_RLL_KP, G_RLL_KD, G_RLL_KI = _GI["RLL_KP"], _GI["RLL_KD"], _GI["RLL_KI"]
G_PTCH_KP, G_PTCH_KD, G_PTCH_KI = _GI["PTCH_KP"], _GI["PTCH_KD"], _GI["PTCH_KI"]
G_YAW_DAMP, G_YAW_P, G_SLIP = _GI["YAW_DAMP"], _GI["YAW_DAMP_P"], _GI["SLIP_KP"]
G_THR_KP, G_THR_KI = _GI["THR_KP"], _GI["THR_KI"]
G_CRS_KP, G_CRS_KI = _GI["CRS_KP"], _GI["CRS_KI"]
G_ALT_KP, G_ALT_KI = _GI["ALT_KP"], _GI["ALT_KI"]
G_LIM_ROLL, G_PMAX, G_PMIN, G_RRATE = (
    _GI["LIM_ROLL_DEG"],
    _GI["LIM_PITCH_MAX"],
    _GI["LIM_PITCH_MIN"],
    _GI["ROLL_RATE_MAX"],
)
G_THR_MIN, G_THR_MAX, G_VMIN, G_VMAX = (
    _GI["THR_MIN"],
    _GI["THR_MAX"],
    _GI["ARSPD_MIN"],
    _GI["ARSPD_MAX"],
)
G_CLIMB, G_CHI_INF, G_K_PATH, G_K_ORBIT = (
    _GI["CLIMB_RATE_MPS"],
    _GI["NAV_CHI_INF_DEG"],
    _GI["NAV_K_PATH"],
    _GI["NAV_K_ORBIT"],
)
N_GAINS = len(GAIN_NAMES)
_DEG_NAMES = frozenset(
    {"LIM_ROLL_DEG", "LIM_PITCH_MAX", "LIM_PITCH_MIN", "ROLL_RATE_MAX", "NAV_CHI_INF_DEG"}
)

_I_MASS, _I_S, _I_G = IDX["mass_kg"], IDX["s_wing_m2"], IDX["g_mps2"]
_I_CL0, _I_CLA, _I_CLDE = IDX["c_l_0"], IDX["c_l_alpha"], IDX["c_l_delta_e"]
_I_CM0, _I_CMA, _I_CMDE = IDX["c_m_0"], IDX["c_m_alpha"], IDX["c_m_delta_e"]
_I_EMAX, _I_AMAX, _I_RMAX = IDX["elevator_max_rad"], IDX["aileron_max_rad"], IDX["rudder_max_rad"]

_I_G3, _I_G4, _I_B = IDX["gamma3"], IDX["gamma4"], IDX["b_m"]
_I_CLR, _I_CNR, _I_CLDA, _I_CNDA = (
    IDX["c_ell_r"],
    IDX["c_n_r"],
    IDX["c_ell_delta_a"],
    IDX["c_n_delta_a"],
)
_INT_BAND_RAD = math.radians(5.0)  # attitude integrators run only near the reference (no windup)

# throttle feed-forward table: trim throttle at these airspeeds (level flight)
THR_TABLE_VA = np.arange(12.0, 42.0, 2.0)


@dataclass(frozen=True)
class TransferCoefficients:
    """Beard & McLain Eq. 5.23-5.28 coefficients at a trim point."""

    a_phi1: float
    a_phi2: float
    a_theta1: float
    a_theta2: float
    a_theta3: float
    a_v1: float
    a_v2: float


def transfer_coefficients(
    airspeed_mps: float = 25.0, params: AerosondeParams = DEFAULT
) -> TransferCoefficients:
    """Linearised roll, pitch and airspeed transfer-function coefficients at level trim."""
    from .dynamics import propeller

    t = compute_trim(airspeed_mps, params=params)
    p = params
    va = airspeed_mps
    g = p.gammas()
    c_p_p = g[2] * p.c_ell_p + g[3] * p.c_n_p
    c_p_da = g[2] * p.c_ell_delta_a + g[3] * p.c_n_delta_a
    qs = 0.5 * p.rho_kgpm3 * va**2 * p.s_wing_m2
    a_phi1 = -qs * p.b_m * c_p_p * p.b_m / (2.0 * va)
    a_phi2 = qs * p.b_m * c_p_da
    k = p.rho_kgpm3 * va**2 * p.c_m * p.s_wing_m2 / (2.0 * p.jy)
    a_theta1 = -k * p.c_m_q * p.c_m / (2.0 * va)
    a_theta2 = -k * p.c_m_alpha
    a_theta3 = k * p.c_m_delta_e
    prm = p.pack()
    dv = 0.01
    dthr_dv = (
        propeller(va + dv, t.throttle, p.rho_kgpm3, prm)[0]
        - propeller(va - dv, t.throttle, p.rho_kgpm3, prm)[0]
    ) / (2 * dv)
    dthr_dt = (
        propeller(va, t.throttle + 0.01, p.rho_kgpm3, prm)[0]
        - propeller(va, t.throttle - 0.01, p.rho_kgpm3, prm)[0]
    ) / 0.02
    cl = p.c_l_0 + p.c_l_alpha * t.alpha_rad
    cd = p.c_d_p + cl**2 / (math.pi * p.e_oswald * p.aspect_ratio)
    a_v1 = (
        p.rho_kgpm3 * va * p.s_wing_m2 / p.mass_kg * (cd + p.c_d_delta_e * t.elevator_rad)
        - dthr_dv / p.mass_kg
    )
    a_v2 = dthr_dt / p.mass_kg
    return TransferCoefficients(a_phi1, a_phi2, a_theta1, a_theta2, a_theta3, a_v1, a_v2)


@dataclass(frozen=True)
class Design:
    """Loop gains from pole placement on the trim model (values in ParamStore units)."""

    gains: dict[str, float]
    coefficients: TransferCoefficients

    def as_params(self) -> dict[str, float]:
        return dict(self.gains)


def design(
    airspeed_mps: float = 20.0,
    wn_roll: float = 10.0,
    zeta_roll: float = 0.707,
    wn_pitch: float = 15.0,
    zeta_pitch: float = 0.707,
    wn_speed: float = 1.5,
    zeta_speed: float = 2.0,
    params: AerosondeParams = DEFAULT,
) -> Design:
    """Successive-loop-closure gains at `airspeed_mps` (the paper's formation speed by default)."""
    c = transfer_coefficients(airspeed_mps, params)
    rll_kp = wn_roll**2 / c.a_phi2
    rll_kd = max(0.0, (2 * zeta_roll * wn_roll - c.a_phi1) / c.a_phi2)
    ptch_kp = (wn_pitch**2 - c.a_theta2) / c.a_theta3
    ptch_kd = (2 * zeta_pitch * wn_pitch - c.a_theta1) / c.a_theta3
    k_theta_dc = 1.0  # the pitch integrator and trim feed-forward make the pitch loop's DC gain 1
    wn_alt = wn_pitch / 30.0
    alt_kp = 2 * 0.9 * wn_alt / (k_theta_dc * airspeed_mps)
    alt_ki = wn_alt**2 / (k_theta_dc * airspeed_mps) * 0.25
    wn_course = wn_roll / 20.0
    g = params.g_mps2
    crs_kp = 2 * 0.9 * wn_course * airspeed_mps / g
    crs_ki = wn_course**2 * airspeed_mps / g * 0.1
    thr_kp = (2 * zeta_speed * wn_speed - c.a_v1) / c.a_v2
    thr_ki = wn_speed**2 / c.a_v2
    gains = {
        "RLL_KP": round(rll_kp, 4),
        "RLL_KD": round(rll_kd, 4),
        "RLL_KI": round(0.1 * rll_kp, 4),
        "PTCH_KP": round(ptch_kp, 4),
        "PTCH_KD": round(ptch_kd, 4),
        "PTCH_KI": round(0.5 * ptch_kp, 4),
        "THR_KP": round(thr_kp, 4),
        "THR_KI": round(thr_ki, 4),
        "CRS_KP": round(crs_kp, 4),
        "CRS_KI": round(crs_ki, 4),
        "ALT_KP": round(alt_kp, 4),
        "ALT_KI": round(alt_ki, 4),
    }
    return Design(gains, c)


def gain_vector(params: ParamStore) -> np.ndarray:
    """The compiled loop's gain/limit vector from the parameter store (degrees -> radians)."""
    out = np.empty(N_GAINS)
    for i, name in enumerate(GAIN_NAMES):
        v = params[name]
        out[i] = math.radians(v) if name in _DEG_NAMES else v
    return out


def throttle_table(params: AerosondeParams = DEFAULT) -> np.ndarray:
    """Trim throttle at THR_TABLE_VA (level flight), for the airspeed loop's feed-forward."""
    return np.array(
        [min(1.0, compute_trim(float(v), params=params).throttle) for v in THR_TABLE_VA]
    )


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


wrap_pi = nb.njit(cache=True)(_wrap)


@nb.njit(cache=True)
def trim_elevator_alpha(
    va: float, load_factor: float, rho: float, prm: np.ndarray
) -> tuple[float, float]:
    """Elevator and α that balance lift = n·m·g and zero pitching moment (linear aero, q = 0)."""
    mass = prm[_I_MASS]
    s = prm[_I_S]
    g = prm[_I_G]
    cl0, cla, clde = prm[_I_CL0], prm[_I_CLA], prm[_I_CLDE]
    cm0, cma, cmde = prm[_I_CM0], prm[_I_CMA], prm[_I_CMDE]
    cl_req = load_factor * mass * g / (0.5 * rho * max(va, 8.0) ** 2 * s)
    # [cla clde; cma cmde] [alpha; de] = [cl_req - cl0; -cm0]
    det = cla * cmde - clde * cma
    alpha = ((cl_req - cl0) * cmde - clde * (-cm0)) / det
    de = (cla * (-cm0) - cma * (cl_req - cl0)) / det
    return de, alpha


@nb.njit(cache=True)
def _interp(x: float, xp: np.ndarray, fp: np.ndarray) -> float:
    """`np.interp` of one value (its formula, clamped at the ends), without the array
    machinery numba's version sets up per call (a tenth of the autopilot step's cost)."""
    n = xp.shape[0]
    if x <= xp[0]:
        return fp[0]
    if x >= xp[n - 1]:
        return fp[n - 1]
    j = 0
    while xp[j + 1] <= x:
        j += 1
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    return slope * (x - xp[j]) + fp[j]


@nb.njit(cache=True)
def control_one(
    x: np.ndarray,
    aux: np.ndarray,
    cmd: np.ndarray,
    path: np.ndarray,
    ap: np.ndarray,
    gains: np.ndarray,
    thr_table: np.ndarray,
    prm: np.ndarray,
    rho: float,
    dt: float,
    out: np.ndarray,
) -> None:
    """One aircraft's autopilot step: from cmd/path and the state x to actuator commands `out`."""
    roll, pitch, yaw = quat_to_euler(x[E0], x[E1], x[E2], x[E3])
    e0, e1, e2, e3 = x[E0], x[E1], x[E2], x[E3]
    u, v, w = x[U], x[V], x[W]
    vn = (
        (e1 * e1 + e0 * e0 - e2 * e2 - e3 * e3) * u
        + 2.0 * (e1 * e2 - e3 * e0) * v
        + 2.0 * (e1 * e3 + e2 * e0) * w
    )
    ve = (
        2.0 * (e1 * e2 + e3 * e0) * u
        + (e2 * e2 + e0 * e0 - e1 * e1 - e3 * e3) * v
        + 2.0 * (e2 * e3 - e1 * e0) * w
    )
    vg = math.sqrt(vn * vn + ve * ve)
    chi = math.atan2(ve, vn) if vg > 1.0 else yaw
    va = aux[AUX_VA]
    alt = -x[PD]
    g = prm[_I_G]
    lim_roll = min(gains[G_LIM_ROLL], cmd[C_BANK_LIMIT])
    if ap[S_INIT] == 0.0:
        ap[S_ALT_REF] = alt
        ap[S_ROLL_REF] = roll
        ap[S_PITCH_REF] = pitch
        ap[S_YAW_LP] = x[R]
        ap[S_INIT] = 1.0

    airspeed_c = min(gains[G_VMAX], max(gains[G_VMIN], cmd[C_AIRSPEED]))
    roll_rate_ff = 0.0
    pitch_rate_ff = 0.0
    if cmd[C_KIND] == KIND_NAV:
        # ---- lateral guidance: path -> course -> bank
        bank_ff = 0.0
        pk = path[PA_KIND]
        chi_c = cmd[C_COURSE]
        if pk == PATH_LINE:
            chi_q = math.atan2(path[PA_QE], path[PA_QN])
            e_py = -math.sin(chi_q) * (x[PN] - path[PA_N]) + math.cos(chi_q) * (x[PE] - path[PA_E])
            chi_c = chi_q - gains[G_CHI_INF] * (2.0 / math.pi) * math.atan(gains[G_K_PATH] * e_py)
        elif pk == PATH_ORBIT:
            dn = x[PN] - path[PA_N]
            de_ = x[PE] - path[PA_E]
            d = math.sqrt(dn * dn + de_ * de_)
            rho_o = max(path[PA_RHO], 1.0)
            lam = path[PA_DIR]
            phi_c = math.atan2(de_, dn)
            chi_c = phi_c + lam * (
                0.5 * math.pi + math.atan(gains[G_K_ORBIT] * (d - rho_o) / rho_o)
            )
            if 0.5 * rho_o < d < 1.5 * rho_o:
                bank_ff = lam * math.atan(vg * vg / (g * rho_o))
        ap[S_COURSE_CMD] = chi_c
        err = wrap_pi(chi_c - chi)
        roll_u = bank_ff + gains[G_CRS_KP] * err + gains[G_CRS_KI] * ap[S_INT_COURSE]
        roll_c = min(lim_roll, max(-lim_roll, roll_u))
        if roll_c == roll_u:
            ap[S_INT_COURSE] += err * dt
        # ---- longitudinal: ramp the altitude reference at the climb rate, PI to pitch
        climb_max = gains[G_CLIMB]
        dh = cmd[C_ALT] - ap[S_ALT_REF]
        step = min(climb_max * dt, max(-climb_max * dt, dh))
        ap[S_ALT_REF] += step
        ap[S_ALT_RATE] = step / dt
        gamma_ff = math.asin(min(0.5, max(-0.5, ap[S_ALT_RATE] / max(va, 5.0))))
        _, alpha_ff = trim_elevator_alpha(va, 1.0 / max(0.3, math.cos(roll)), rho, prm)
        herr = ap[S_ALT_REF] - alt
        pitch_u = alpha_ff + gamma_ff + gains[G_ALT_KP] * herr + gains[G_ALT_KI] * ap[S_INT_ALT]
        pitch_c = min(gains[G_PMAX], max(gains[G_PMIN], pitch_u))
        if pitch_c == pitch_u:
            ap[S_INT_ALT] += herr * dt
        thrust_c = -1.0
    else:
        if cmd[C_RATE_MODE] > 0.5:
            ap[S_ROLL_REF] = min(lim_roll, max(-lim_roll, ap[S_ROLL_REF] + cmd[C_ROLL_RATE] * dt))
            ap[S_PITCH_REF] = min(
                gains[G_PMAX], max(gains[G_PMIN], ap[S_PITCH_REF] + cmd[C_PITCH_RATE] * dt)
            )
            roll_c = ap[S_ROLL_REF]
            pitch_c = ap[S_PITCH_REF]
        else:
            roll_c = min(lim_roll, max(-lim_roll, cmd[C_ROLL]))
            pitch_c = min(gains[G_PMAX], max(gains[G_PMIN], cmd[C_PITCH]))
        roll_rate_ff = cmd[C_ROLL_RATE]
        pitch_rate_ff = cmd[C_PITCH_RATE]
        thrust_c = cmd[C_THRUST]
        ap[S_ALT_REF] = alt
        ap[S_INT_ALT] = 0.0
        ap[S_INT_COURSE] = 0.0

    # ---- roll-angle command rate limit, then roll -> aileron
    rr = gains[G_RRATE]
    if cmd[C_RATE_MODE] < 0.5:
        d_roll = min(rr * dt, max(-rr * dt, roll_c - ap[S_ROLL_REF]))
        ap[S_ROLL_REF] += d_roll
        if cmd[C_KIND] != KIND_NAV:
            ap[S_PITCH_REF] = pitch_c
    roll_ref = ap[S_ROLL_REF]
    e_roll = roll_ref - roll
    # steady-turn feed-forward: the aileron that cancels the roll moment of the turn's yaw rate
    va_s = max(va, 5.0)
    r_turn = g * math.tan(roll_ref) * math.cos(roll_ref) / va_s
    c_p_r = prm[_I_G3] * prm[_I_CLR] + prm[_I_G4] * prm[_I_CNR]
    c_p_da = prm[_I_G3] * prm[_I_CLDA] + prm[_I_G4] * prm[_I_CNDA]
    da_ff = -c_p_r * r_turn * prm[_I_B] / (2.0 * va_s) / c_p_da
    da_u = (
        da_ff
        + gains[G_RLL_KP] * e_roll
        + gains[G_RLL_KD] * (roll_rate_ff - x[P])
        + gains[G_RLL_KI] * ap[S_INT_ROLL]
    )
    amax = prm[_I_AMAX]
    da = min(amax, max(-amax, da_u))
    if da == da_u and abs(e_roll) < _INT_BAND_RAD:
        ap[S_INT_ROLL] += e_roll * dt
    # ---- pitch -> elevator with trim feed-forward at the current load factor
    n_load = 1.0 / max(0.3, math.cos(roll) * math.cos(pitch))
    de_ff, _ = trim_elevator_alpha(va, n_load, rho, prm)
    # steady-turn pitch rate is not an error: psi_dot sin(phi) cos(theta)
    psi_dot = g * math.tan(roll) / max(va, 5.0)
    q_ff = psi_dot * math.sin(roll) * math.cos(pitch) + pitch_rate_ff
    e_pitch = pitch_c - pitch
    de_u = (
        de_ff
        + gains[G_PTCH_KP] * e_pitch
        + gains[G_PTCH_KD] * (q_ff - x[Q])
        + gains[G_PTCH_KI] * ap[S_INT_PITCH]
    )
    emax = prm[_I_EMAX]
    de = min(emax, max(-emax, de_u))
    if de == de_u and abs(e_pitch) < _INT_BAND_RAD:
        ap[S_INT_PITCH] += e_pitch * dt
    # ---- yaw damper (washed-out yaw rate) and sideslip -> rudder
    # the body yaw rate of a coordinated turn at the present bank is not an error to damp
    r_err = x[R] - g * math.sin(roll) * math.cos(pitch) / va_s
    ap[S_YAW_LP] += gains[G_YAW_P] * (r_err - ap[S_YAW_LP]) * dt
    # C_n_delta_r < 0: positive rudder yaws the nose left, so damping r > 0 needs positive rudder;
    # sideslip beta > 0 (air from the right) needs the nose right: negative rudder
    dr = gains[G_YAW_DAMP] * (r_err - ap[S_YAW_LP]) - gains[G_SLIP] * aux[AUX_BETA]
    rmax = prm[_I_RMAX]
    dr = min(rmax, max(-rmax, dr))
    # ---- airspeed -> throttle (or the commanded thrust)
    if thrust_c >= 0.0:
        dt_c = thrust_c
        ap[S_INT_SPEED] = 0.0
    else:
        ff = _interp(airspeed_c, THR_TABLE_VA, thr_table)
        verr = airspeed_c - va
        dt_u = ff + gains[G_THR_KP] * verr + gains[G_THR_KI] * ap[S_INT_SPEED]
        dt_c = min(gains[G_THR_MAX], max(gains[G_THR_MIN], dt_u))
        if dt_c == dt_u:
            ap[S_INT_SPEED] += verr * dt
    out[0] = de
    out[1] = da
    out[2] = dr
    out[3] = dt_c


@nb.njit(cache=True)
def _advance_one(
    k: int,
    xs: np.ndarray,
    act: np.ndarray,
    ap: np.ndarray,
    cmd: np.ndarray,
    path: np.ndarray,
    gains: np.ndarray,
    thr_table: np.ndarray,
    prm: np.ndarray,
    wind_ned: np.ndarray,
    gust_body: np.ndarray,
    rho: np.ndarray,
    dt: float,
    work: np.ndarray,
    aux: np.ndarray,
    act_cmd: np.ndarray,
) -> None:
    """Aircraft k of the fleet, one step: autopilot -> actuators -> RK4 (in place); ``gains``
    holds a row per aircraft (`gain_vector`: aircraft of different parameters in one fleet)."""
    control_one(
        xs[k], aux[k], cmd[k], path[k], ap[k], gains[k], thr_table, prm, rho[k], dt, act_cmd[k]
    )
    actuate(act[k], act_cmd[k], prm, dt)
    rk4_one(xs[k], act[k], wind_ned[k], gust_body[k], rho[k], prm, dt, work[k], aux[k])


@nb.njit(cache=True)
def fleet_step(
    xs: np.ndarray,
    act: np.ndarray,
    ap: np.ndarray,
    cmd: np.ndarray,
    path: np.ndarray,
    gains: np.ndarray,
    thr_table: np.ndarray,
    prm: np.ndarray,
    wind_ned: np.ndarray,
    gust_body: np.ndarray,
    rho: np.ndarray,
    dt: float,
    work: np.ndarray,
    aux: np.ndarray,
    act_cmd: np.ndarray,
) -> None:
    """Advance N aircraft one step: autopilot -> actuators -> RK4. All arrays (N, ...), in place."""
    for k in range(xs.shape[0]):
        _advance_one(
            k,
            xs,
            act,
            ap,
            cmd,
            path,
            gains,
            thr_table,
            prm,
            wind_ned,
            gust_body,
            rho,
            dt,
            work,
            aux,
            act_cmd,
        )


@nb.njit(cache=True, parallel=True)
def fleet_step_parallel(
    xs: np.ndarray,
    act: np.ndarray,
    ap: np.ndarray,
    cmd: np.ndarray,
    path: np.ndarray,
    gains: np.ndarray,
    thr_table: np.ndarray,
    prm: np.ndarray,
    wind_ned: np.ndarray,
    gust_body: np.ndarray,
    rho: np.ndarray,
    dt: float,
    work: np.ndarray,
    aux: np.ndarray,
    act_cmd: np.ndarray,
) -> None:
    """`fleet_step` with the vehicle loop spread over the cores (for large N; same arithmetic)."""
    for k in nb.prange(xs.shape[0]):
        _advance_one(
            k,
            xs,
            act,
            ap,
            cmd,
            path,
            gains,
            thr_table,
            prm,
            wind_ned,
            gust_body,
            rho,
            dt,
            work,
            aux,
            act_cmd,
        )


PARALLEL_MIN_N = 64  # below this, thread start-up costs more than it saves


keep_fresh(globals())  # `jit_cache`: recompile when a source this module imports changed
