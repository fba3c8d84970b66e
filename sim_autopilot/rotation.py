"""Quaternion <-> Euler (3-2-1) conversions for the simulator, scalar-first [w, x, y, z]."""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .jit_cache import keep_fresh


@nb.njit(cache=True)
def euler_to_quat(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Body->NED quaternion for 3-2-1 Euler angles (yaw, then pitch, then roll)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    q = np.empty(4)
    q[0] = cy * cp * cr + sy * sp * sr
    q[1] = cy * cp * sr - sy * sp * cr
    q[2] = cy * sp * cr + sy * cp * sr
    q[3] = sy * cp * cr - cy * sp * sr
    return q


@nb.njit(cache=True)
def quat_to_euler(e0: float, e1: float, e2: float, e3: float) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad of a body->NED quaternion; pitch clamped at ±90°."""
    roll = math.atan2(2.0 * (e0 * e1 + e2 * e3), e0 * e0 + e3 * e3 - e1 * e1 - e2 * e2)
    s = 2.0 * (e0 * e2 - e1 * e3)
    pitch = math.asin(min(1.0, max(-1.0, s)))
    yaw = math.atan2(2.0 * (e0 * e3 + e1 * e2), e0 * e0 + e1 * e1 - e2 * e2 - e3 * e3)
    return roll, pitch, yaw


keep_fresh(globals())  # `jit_cache`: recompile when a source this module imports changed
