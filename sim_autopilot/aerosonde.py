"""Aerosonde UAV parameters, with their sources, packed for the compiled dynamics.

Source for every value unless noted: Beard & McLain, *Small Unmanned Aircraft: Theory and
Practice*, 2nd ed., book code `mavsim_public`, `mavsim_python/parameters/aerosonde_parameters.py`
(descended from the Unmanned Dynamics AeroSim Aerosonde model the paper used). Where the book's
MATLAB and Python copies disagree, the values that reproduce the published chapter 4 check are
used: C_n_p = +0.069 and C_ell_r = 0.25 (see docs/aerosonde.md).
Actuator limits: the book's chapter 6 (aileron/elevator ±45°); rates and lags are this project's
choice for a small servo-driven airframe (stated below, configurable).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class AerosondeParams:
    # --- mass and inertia (kg, kg m^2)
    mass_kg: float = 11.0
    jx: float = 0.8244
    jy: float = 1.135
    jz: float = 1.759
    jxz: float = 0.1204
    # --- geometry (m^2, m)
    s_wing_m2: float = 0.55
    b_m: float = 2.8956
    c_m: float = 0.18994
    e_oswald: float = 0.9
    # --- environment
    rho_kgpm3: float = 1.2682  # book constant density
    g_mps2: float = 9.81
    # --- longitudinal
    c_l_0: float = 0.23
    c_l_alpha: float = 5.61
    c_l_q: float = 7.95
    c_l_delta_e: float = 0.13
    c_d_0: float = 0.043
    c_d_alpha: float = 0.03
    c_d_q: float = 0.0
    c_d_delta_e: float = 0.0135
    c_d_p: float = 0.0
    c_m_0: float = 0.0135
    c_m_alpha: float = -2.74
    c_m_q: float = -38.21
    c_m_delta_e: float = -0.99
    stall_m: float = 50.0
    alpha0_rad: float = 0.47
    epsilon: float = 0.16
    # --- lateral
    c_y_0: float = 0.0
    c_y_beta: float = -0.98
    c_y_p: float = 0.0
    c_y_r: float = 0.0
    c_y_delta_a: float = 0.075
    c_y_delta_r: float = 0.19
    c_ell_0: float = 0.0
    c_ell_beta: float = -0.13
    c_ell_p: float = -0.51
    c_ell_r: float = 0.25
    c_ell_delta_a: float = 0.17
    c_ell_delta_r: float = 0.0024
    c_n_0: float = 0.0
    c_n_beta: float = 0.073
    c_n_p: float = 0.069
    c_n_r: float = -0.095
    c_n_delta_a: float = -0.011
    c_n_delta_r: float = -0.069
    # --- propeller and motor
    d_prop_m: float = 20.0 * 0.0254
    kv_vs_per_rad: float = 60.0 / (2.0 * math.pi * 145.0)
    kq_nm_per_a: float = 60.0 / (2.0 * math.pi * 145.0)
    r_motor_ohm: float = 0.042
    i0_a: float = 1.5
    v_max_v: float = 3.7 * 12
    c_q2: float = -0.01664
    c_q1: float = 0.004970
    c_q0: float = 0.005230
    c_t2: float = -0.1079
    c_t1: float = -0.06044
    c_t0: float = 0.09357
    # --- actuators: limits (book ch. 6), rates and first-order lags (this project's choice)
    elevator_max_rad: float = math.radians(45.0)
    aileron_max_rad: float = math.radians(45.0)
    rudder_max_rad: float = math.radians(30.0)
    surface_rate_max_radps: float = math.radians(300.0)
    throttle_rate_max_ps: float = 2.0
    surface_tau_s: float = 0.02
    throttle_tau_s: float = 0.05

    @property
    def aspect_ratio(self) -> float:
        return self.b_m**2 / self.s_wing_m2

    def gammas(self) -> tuple[float, ...]:
        """Beard & McLain Eq. 3.13 inertia combinations Γ1…Γ8."""
        jx, jy, jz, jxz = self.jx, self.jy, self.jz, self.jxz
        g = jx * jz - jxz**2
        return (
            jxz * (jx - jy + jz) / g,
            (jz * (jz - jy) + jxz**2) / g,
            jz / g,
            jxz / g,
            (jz - jx) / jy,
            jxz / jy,
            ((jx - jy) * jx + jxz**2) / g,
            jx / g,
        )

    def pack(self) -> np.ndarray:
        """Flat float64 array in field order, then AR and Γ1…Γ8, for the compiled kernels."""
        vals = [float(v) for v in asdict(self).values()]
        return np.array([*vals, self.aspect_ratio, *self.gammas()], dtype=np.float64)


FIELD_NAMES: tuple[str, ...] = tuple(AerosondeParams.__dataclass_fields__)
# Index constants into AerosondeParams.pack(); the kernels read parameters through these.
IDX: dict[str, int] = {name: i for i, name in enumerate(FIELD_NAMES)}
IDX["aspect_ratio"] = len(FIELD_NAMES)
for _k in range(8):
    IDX[f"gamma{_k + 1}"] = len(FIELD_NAMES) + 1 + _k

DEFAULT = AerosondeParams()
