"""6-DOF nonlinear Aerosonde dynamics in NED with quaternion attitude, fixed-step RK4, compiled.

Model: Beard & McLain, *Small Unmanned Aircraft*, 2nd ed., ch. 3 (kinematics and rigid-body
dynamics, Eq. 3.14-3.17 with quaternions, appendix B) and ch. 4 (forces and moments: stall-blended
lift, the quadratic "parabolic" drag of docs/aerosonde.md, and the propeller model
with motor voltage V_in = V_max·δt). These forms reproduce the book code's published chapter 4
check values (tests/test_dynamics_reference.py).

Arrays carry a leading vehicle dimension so that one call advances one aircraft (SITL) or
thousands (Monte Carlo); there is one copy of the equations, compiled with numba, and the loop
over vehicles is the only thing that differs between the two uses.

State x (13): pn, pe, pd [m, NED at home], u, v, w [m/s, body], e0, e1, e2, e3 [quaternion,
scalar first, body->NED], p, q, r [rad/s, body].
Controls δ (4): elevator, aileron, rudder [rad], throttle [0..1].
Wind: steady wind in NED (m/s) plus gust along body axes (m/s), held over a step.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .aerosonde import DEFAULT, IDX, AerosondeParams
from .jit_cache import keep_fresh

N_STATE = 13
PN, PE, PD, U, V, W, E0, E1, E2, E3, P, Q, R = range(13)
N_CTRL = 4
DE, DA, DR, DT = range(4)
N_AUX = 8
AUX_VA, AUX_ALPHA, AUX_BETA, AUX_THRUST, AUX_TORQUE, AUX_AX, AUX_AY, AUX_AZ = range(8)

# compile-time constants for the kernels
_MASS = IDX["mass_kg"]
_JY = IDX["jy"]
_S = IDX["s_wing_m2"]
_B = IDX["b_m"]
_C = IDX["c_m"]
_E_OSW = IDX["e_oswald"]
_G = IDX["g_mps2"]
_CL0 = IDX["c_l_0"]
_CLA = IDX["c_l_alpha"]
_CLQ = IDX["c_l_q"]
_CLDE = IDX["c_l_delta_e"]
_CDQ = IDX["c_d_q"]
_CDDE = IDX["c_d_delta_e"]
_CDP = IDX["c_d_p"]
_CM0 = IDX["c_m_0"]
_CMA = IDX["c_m_alpha"]
_CMQ = IDX["c_m_q"]
_CMDE = IDX["c_m_delta_e"]
_M_ST = IDX["stall_m"]
_A0 = IDX["alpha0_rad"]
_CY0 = IDX["c_y_0"]
_CYB = IDX["c_y_beta"]
_CYP = IDX["c_y_p"]
_CYR = IDX["c_y_r"]
_CYDA = IDX["c_y_delta_a"]
_CYDR = IDX["c_y_delta_r"]
_CL_0 = IDX["c_ell_0"]
_CL_B = IDX["c_ell_beta"]
_CL_P = IDX["c_ell_p"]
_CL_R = IDX["c_ell_r"]
_CL_DA = IDX["c_ell_delta_a"]
_CL_DR = IDX["c_ell_delta_r"]
_CN0 = IDX["c_n_0"]
_CNB = IDX["c_n_beta"]
_CNP = IDX["c_n_p"]
_CNR = IDX["c_n_r"]
_CNDA = IDX["c_n_delta_a"]
_CNDR = IDX["c_n_delta_r"]
_DPROP = IDX["d_prop_m"]
_KV = IDX["kv_vs_per_rad"]
_KQ = IDX["kq_nm_per_a"]
_RM = IDX["r_motor_ohm"]
_I0 = IDX["i0_a"]
_VMAX = IDX["v_max_v"]
_CQ2 = IDX["c_q2"]
_CQ1 = IDX["c_q1"]
_CQ0 = IDX["c_q0"]
_CT2 = IDX["c_t2"]
_CT1 = IDX["c_t1"]
_CT0 = IDX["c_t0"]
_EMAX = IDX["elevator_max_rad"]
_AMAX = IDX["aileron_max_rad"]
_RMAX = IDX["rudder_max_rad"]
_SRATE = IDX["surface_rate_max_radps"]
_TRATE = IDX["throttle_rate_max_ps"]
_STAU = IDX["surface_tau_s"]
_TTAU = IDX["throttle_tau_s"]
_AR = IDX["aspect_ratio"]
_G1, _G2, _G3, _G4, _G5, _G6, _G7, _G8 = (IDX[f"gamma{k}"] for k in range(1, 9))

_VA_MIN = 0.1  # m/s; below this the aerodynamic angles are taken as zero


@nb.njit(cache=True, fastmath=False)
def propeller(va: float, delta_t: float, rho: float, prm: np.ndarray) -> tuple[float, float]:
    """Thrust (N) and torque (N m) of the Aerosonde motor/propeller at airspeed `va`, throttle."""
    d = prm[_DPROP]
    kq = prm[_KQ]
    r = prm[_RM]
    v_in = prm[_VMAX] * delta_t
    a = rho * d**5 * prm[_CQ0] / (2.0 * math.pi) ** 2
    b = rho * d**4 * prm[_CQ1] * va / (2.0 * math.pi) + kq * prm[_KV] / r
    c = rho * d**3 * prm[_CQ2] * va * va - kq * v_in / r + kq * prm[_I0]
    disc = b * b - 4.0 * a * c
    if disc < 0.0:
        disc = 0.0
    omega = (-b + math.sqrt(disc)) / (2.0 * a)
    if omega < 1e-6:
        omega = 1e-6
    j = 2.0 * math.pi * va / (omega * d)
    ct = prm[_CT2] * j * j + prm[_CT1] * j + prm[_CT0]
    cq = prm[_CQ2] * j * j + prm[_CQ1] * j + prm[_CQ0]
    n2 = (omega / (2.0 * math.pi)) ** 2
    return rho * n2 * d**4 * ct, rho * n2 * d**5 * cq


@nb.njit(cache=True)
def forces_moments(
    x: np.ndarray,
    delta: np.ndarray,
    wind_ned: np.ndarray,
    gust_body: np.ndarray,
    rho: float,
    prm: np.ndarray,
    fm: np.ndarray,
    aux: np.ndarray,
) -> None:
    """Body forces (incl. gravity) and moments into fm[0:6]; Va, α, β, T, Q, specific force to aux."""
    e0, e1, e2, e3 = x[E0], x[E1], x[E2], x[E3]
    # NED -> body for the steady wind: R^T w
    r11 = e0 * e0 + e1 * e1 - e2 * e2 - e3 * e3
    r12 = 2.0 * (e1 * e2 - e0 * e3)
    r13 = 2.0 * (e1 * e3 + e0 * e2)
    r21 = 2.0 * (e1 * e2 + e0 * e3)
    r22 = e0 * e0 - e1 * e1 + e2 * e2 - e3 * e3
    r23 = 2.0 * (e2 * e3 - e0 * e1)
    r31 = 2.0 * (e1 * e3 - e0 * e2)
    r32 = 2.0 * (e2 * e3 + e0 * e1)
    r33 = e0 * e0 - e1 * e1 - e2 * e2 + e3 * e3
    wn, we, wd = wind_ned[0], wind_ned[1], wind_ned[2]
    uw = r11 * wn + r21 * we + r31 * wd + gust_body[0]
    vw = r12 * wn + r22 * we + r32 * wd + gust_body[1]
    ww = r13 * wn + r23 * we + r33 * wd + gust_body[2]
    ur = x[U] - uw
    vr = x[V] - vw
    wr = x[W] - ww
    va = math.sqrt(ur * ur + vr * vr + wr * wr)
    if va > _VA_MIN:
        alpha = math.atan2(wr, ur)
        sb = vr / va
        beta = math.asin(min(1.0, max(-1.0, sb)))
    else:
        alpha = 0.0
        beta = 0.0
    p, q, r = x[P], x[Q], x[R]
    de, da, dr, dt = delta[DE], delta[DA], delta[DR], delta[DT]
    mg = prm[_MASS] * prm[_G]
    # gravity in body axes: R^T [0, 0, mg]
    fgx = mg * r31
    fgy = mg * r32
    fgz = mg * r33
    qbar = 0.5 * rho * va * va * prm[_S]
    b = prm[_B]
    c = prm[_C]
    # stall blend (Beard Eq. 4.10)
    m = prm[_M_ST]
    a0 = prm[_A0]
    ex1 = math.exp(min(-m * (alpha - a0), 700.0))
    ex2 = math.exp(min(m * (alpha + a0), 700.0))
    sigma = (1.0 + ex1 + ex2) / ((1.0 + ex1) * (1.0 + ex2))
    sa = math.sin(alpha)
    ca = math.cos(alpha)
    cl_lin = prm[_CL0] + prm[_CLA] * alpha
    sign_a = 1.0 if alpha >= 0.0 else -1.0
    cl = (1.0 - sigma) * cl_lin + sigma * 2.0 * sign_a * sa * sa * ca
    cd = prm[_CDP] + cl_lin * cl_lin / (math.pi * prm[_E_OSW] * prm[_AR])
    if va > _VA_MIN:
        qn = c / (2.0 * va) * q
        pn_ = b / (2.0 * va) * p
        rn = b / (2.0 * va) * r
    else:
        qn = 0.0
        pn_ = 0.0
        rn = 0.0
    f_lift = qbar * (cl + prm[_CLQ] * qn + prm[_CLDE] * de)
    f_drag = qbar * (cd + prm[_CDQ] * qn + prm[_CDDE] * de)
    thrust, torque = propeller(va, dt, rho, prm)
    fax = -ca * f_drag + sa * f_lift + thrust
    faz = -sa * f_drag - ca * f_lift
    fay = qbar * (
        prm[_CY0]
        + prm[_CYB] * beta
        + prm[_CYP] * pn_
        + prm[_CYR] * rn
        + prm[_CYDA] * da
        + prm[_CYDR] * dr
    )
    l_m = (
        qbar
        * b
        * (
            prm[_CL_0]
            + prm[_CL_B] * beta
            + prm[_CL_P] * pn_
            + prm[_CL_R] * rn
            + prm[_CL_DA] * da
            + prm[_CL_DR] * dr
        )
        - torque
    )
    m_m = qbar * c * (prm[_CM0] + prm[_CMA] * alpha + prm[_CMQ] * qn + prm[_CMDE] * de)
    n_m = (
        qbar
        * b
        * (
            prm[_CN0]
            + prm[_CNB] * beta
            + prm[_CNP] * pn_
            + prm[_CNR] * rn
            + prm[_CNDA] * da
            + prm[_CNDR] * dr
        )
    )
    fm[0] = fax + fgx
    fm[1] = fay + fgy
    fm[2] = faz + fgz
    fm[3] = l_m
    fm[4] = m_m
    fm[5] = n_m
    inv_m = 1.0 / prm[_MASS]
    aux[AUX_VA] = va
    aux[AUX_ALPHA] = alpha
    aux[AUX_BETA] = beta
    aux[AUX_THRUST] = thrust
    aux[AUX_TORQUE] = torque
    aux[AUX_AX] = fax * inv_m
    aux[AUX_AY] = fay * inv_m
    aux[AUX_AZ] = faz * inv_m


@nb.njit(cache=True)
def derivatives(
    x: np.ndarray,
    delta: np.ndarray,
    wind_ned: np.ndarray,
    gust_body: np.ndarray,
    rho: float,
    prm: np.ndarray,
    xdot: np.ndarray,
    fm: np.ndarray,
    aux: np.ndarray,
) -> None:
    """State derivative (Beard Eq. 3.14-3.17, quaternion form) into xdot."""
    forces_moments(x, delta, wind_ned, gust_body, rho, prm, fm, aux)
    u, v, w = x[U], x[V], x[W]
    e0, e1, e2, e3 = x[E0], x[E1], x[E2], x[E3]
    p, q, r = x[P], x[Q], x[R]
    xdot[PN] = (
        (e1 * e1 + e0 * e0 - e2 * e2 - e3 * e3) * u
        + 2.0 * (e1 * e2 - e3 * e0) * v
        + 2.0 * (e1 * e3 + e2 * e0) * w
    )
    xdot[PE] = (
        2.0 * (e1 * e2 + e3 * e0) * u
        + (e2 * e2 + e0 * e0 - e1 * e1 - e3 * e3) * v
        + 2.0 * (e2 * e3 - e1 * e0) * w
    )
    xdot[PD] = (
        2.0 * (e1 * e3 - e2 * e0) * u
        + 2.0 * (e2 * e3 + e1 * e0) * v
        + (e3 * e3 + e0 * e0 - e1 * e1 - e2 * e2) * w
    )
    inv_m = 1.0 / prm[_MASS]
    xdot[U] = r * v - q * w + fm[0] * inv_m
    xdot[V] = p * w - r * u + fm[1] * inv_m
    xdot[W] = q * u - p * v + fm[2] * inv_m
    # quaternion kinematics with a gentle norm-restoring term (Beard appendix B)
    lam = 100.0 * (1.0 - (e0 * e0 + e1 * e1 + e2 * e2 + e3 * e3))
    xdot[E0] = 0.5 * (lam * e0 - p * e1 - q * e2 - r * e3)
    xdot[E1] = 0.5 * (p * e0 + lam * e1 + r * e2 - q * e3)
    xdot[E2] = 0.5 * (q * e0 - r * e1 + lam * e2 + p * e3)
    xdot[E3] = 0.5 * (r * e0 + q * e1 - p * e2 + lam * e3)
    l_m, m_m, n_m = fm[3], fm[4], fm[5]
    xdot[P] = prm[_G1] * p * q - prm[_G2] * q * r + prm[_G3] * l_m + prm[_G4] * n_m
    xdot[Q] = prm[_G5] * p * r - prm[_G6] * (p * p - r * r) + m_m / prm[_JY]
    xdot[R] = prm[_G7] * p * q - prm[_G1] * q * r + prm[_G4] * l_m + prm[_G8] * n_m


@nb.njit(cache=True)
def rk4_one(
    x: np.ndarray,
    delta: np.ndarray,
    wind_ned: np.ndarray,
    gust_body: np.ndarray,
    rho: float,
    prm: np.ndarray,
    dt: float,
    work: np.ndarray,
    aux: np.ndarray,
) -> None:
    """Advance one aircraft's state x in place by dt (classic RK4); aux holds outputs at the end.

    work is a (6, 13) scratch array: k1..k4, the stage state, and forces/moments.
    """
    k1 = work[0]
    k2 = work[1]
    k3 = work[2]
    k4 = work[3]
    xs = work[4]
    fm = work[5]
    derivatives(x, delta, wind_ned, gust_body, rho, prm, k1, fm, aux)
    for i in range(N_STATE):
        xs[i] = x[i] + 0.5 * dt * k1[i]
    derivatives(xs, delta, wind_ned, gust_body, rho, prm, k2, fm, aux)
    for i in range(N_STATE):
        xs[i] = x[i] + 0.5 * dt * k2[i]
    derivatives(xs, delta, wind_ned, gust_body, rho, prm, k3, fm, aux)
    for i in range(N_STATE):
        xs[i] = x[i] + dt * k3[i]
    derivatives(xs, delta, wind_ned, gust_body, rho, prm, k4, fm, aux)
    for i in range(N_STATE):
        x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    nrm = math.sqrt(x[E0] ** 2 + x[E1] ** 2 + x[E2] ** 2 + x[E3] ** 2)
    for i in range(E0, E3 + 1):
        x[i] /= nrm
    # outputs (airspeed, angles, specific force) at the new state
    forces_moments(x, delta, wind_ned, gust_body, rho, prm, fm, aux)


@nb.njit(cache=True)
def actuate(act: np.ndarray, cmd: np.ndarray, prm: np.ndarray, dt: float) -> None:
    """Move one aircraft's actuator positions `act` toward `cmd`: limits, first-order lag, rate limit."""
    lim0 = prm[_EMAX]
    lim1 = prm[_AMAX]
    lim2 = prm[_RMAX]
    for i in range(3):
        lim = lim0 if i == 0 else (lim1 if i == 1 else lim2)
        c = min(lim, max(-lim, cmd[i]))
        rate = (c - act[i]) / max(prm[_STAU], dt)
        rmax = prm[_SRATE]
        rate = min(rmax, max(-rmax, rate))
        act[i] = min(lim, max(-lim, act[i] + rate * dt))
    c = min(1.0, max(0.0, cmd[3]))
    rate = (c - act[3]) / max(prm[_TTAU], dt)
    rate = min(prm[_TRATE], max(-prm[_TRATE], rate))
    act[3] = min(1.0, max(0.0, act[3] + rate * dt))


@nb.njit(cache=True)
def step_batch(
    xs: np.ndarray,
    act: np.ndarray,
    act_cmd: np.ndarray,
    wind_ned: np.ndarray,
    gust_body: np.ndarray,
    rho: np.ndarray,
    prm: np.ndarray,
    dt: float,
    work: np.ndarray,
    aux: np.ndarray,
) -> None:
    """Advance N aircraft by dt: actuators toward act_cmd, then RK4 on the rigid body.

    xs (N,13), act and act_cmd (N,4), wind_ned and gust_body (N,3), rho (N,), work (N,6,13),
    aux (N,8). All updated in place.
    """
    for k in range(xs.shape[0]):
        actuate(act[k], act_cmd[k], prm, dt)
        rk4_one(xs[k], act[k], wind_ned[k], gust_body[k], rho[k], prm, dt, work[k], aux[k])


def initial_state(
    n_m: float,
    e_m: float,
    d_m: float,
    airspeed_mps: float,
    heading_rad: float,
    alpha_rad: float = 0.0,
) -> np.ndarray:
    """Wings-level state at a position, heading and airspeed, pitched by alpha (level flight)."""
    x = np.zeros(N_STATE)
    x[PN], x[PE], x[PD] = n_m, e_m, d_m
    x[U] = airspeed_mps * math.cos(alpha_rad)
    x[W] = airspeed_mps * math.sin(alpha_rad)
    # yaw then pitch (3-2-1 with roll 0)
    cy, sy = math.cos(heading_rad / 2), math.sin(heading_rad / 2)
    cp, sp = math.cos(alpha_rad / 2), math.sin(alpha_rad / 2)
    x[E0] = cy * cp
    x[E1] = -sy * sp
    x[E2] = cy * sp
    x[E3] = sy * cp
    return x


def forces_moments_py(
    x: np.ndarray,
    delta: np.ndarray,
    wind_ned: np.ndarray | None = None,
    gust_body: np.ndarray | None = None,
    params: AerosondeParams = DEFAULT,
    rho: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Convenience wrapper for one aircraft: (forces+moments (6,), aux (8,))."""
    fm = np.zeros(6)
    aux = np.zeros(N_AUX)
    forces_moments(
        np.asarray(x, dtype=float),
        np.asarray(delta, dtype=float),
        np.zeros(3) if wind_ned is None else np.asarray(wind_ned, dtype=float),
        np.zeros(3) if gust_body is None else np.asarray(gust_body, dtype=float),
        params.rho_kgpm3 if rho is None else rho,
        params.pack(),
        fm,
        aux,
    )
    return fm, aux


keep_fresh(globals())  # `jit_cache`: recompile when a source this module imports changed
