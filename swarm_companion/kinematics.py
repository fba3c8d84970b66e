"""What guidance knows of one vehicle (or a batch): position, velocity, attitude, airspeed, rates.

`KinematicState` holds arrays (leading axis = vehicle) and is checked on entry;
`ScalarKinematics` is one vehicle in plain floats, the daemon's per-cycle form
(`scalar_kinematics` checks it the same way). Frames and units: ``pos_ned_m`` and
``vel_ned_mps`` in the swarm's local NED frame, ``q_body_to_ned`` ``[w, x, y, z]``,
``omega_body_radps`` ``[p, q, r]``, ``airspeed_mps`` true airspeed. Also the small vector
helpers and thresholds the guidance modules share. Pure: no I/O.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from swarm_companion.frames import (
    FloatArray,
    dcm_to_euler,
    euler_from_unit_quat,
    quat_normalize,
    quat_to_dcm,
    unit_quat,
)

EPS_RANGE_M = 1e-6
EPS_SPEED_MPS = 1e-6
# Below this |sin| of the angle between V and the line of sight the target counts as dead
# ahead or dead behind: no usable perpendicular direction from the geometry.
EPS_SIN = 1e-9
# Below this horizontal speed the course is undefined and the heading (yaw) is used instead.
MIN_COURSE_SPEED_MPS = 1.0


Vec3 = tuple[float, float, float]


def as_vec3(x: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape == (3,):  # one vector: three math.isfinite calls beat np.isfinite().all()
        a, b, c = arr.tolist()
        if math.isfinite(a) and math.isfinite(b) and math.isfinite(c):
            return arr
        raise ValueError(f"{name}: every entry must be finite")
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"{name}: last axis must have length 3, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: every entry must be finite")
    return arr


def dot(a: FloatArray, b: FloatArray) -> FloatArray:
    return np.asarray(np.sum(a * b, axis=-1), dtype=np.float64)


def norm(a: FloatArray) -> FloatArray:
    return np.asarray(np.linalg.norm(a, axis=-1), dtype=np.float64)


@dataclass(frozen=True)
class KinematicState:
    """What guidance needs of one vehicle (or a batch: leading axis = vehicle).

    ``pos_ned_m`` (..., 3) position in local NED, m; ``vel_ned_mps`` (..., 3) ground velocity
    in NED, m/s; ``q_body_to_ned`` (..., 4) attitude ``[w, x, y, z]`` (normalised on entry);
    ``airspeed_mps`` (...) true airspeed, m/s; ``omega_body_radps`` (..., 3) body rates
    ``[p, q, r]`` in rad/s, or None when unknown. Inputs are checked: wrong shapes or
    non-finite values raise ValueError naming the field.
    """

    pos_ned_m: FloatArray
    vel_ned_mps: FloatArray
    q_body_to_ned: FloatArray
    airspeed_mps: FloatArray
    omega_body_radps: FloatArray | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "pos_ned_m", as_vec3(self.pos_ned_m, "KinematicState.pos_ned_m"))
        set_(self, "vel_ned_mps", as_vec3(self.vel_ned_mps, "KinematicState.vel_ned_mps"))
        try:
            q = quat_normalize(self.q_body_to_ned)
        except ValueError as exc:
            raise ValueError(f"KinematicState.q_body_to_ned: {exc}") from None
        set_(self, "q_body_to_ned", q)
        airspeed = np.asarray(self.airspeed_mps, dtype=np.float64)
        if airspeed.ndim == 0:
            v = float(airspeed)
            bad_airspeed = not (math.isfinite(v) and v >= 0.0)
        else:
            bad_airspeed = not np.all(np.isfinite(airspeed)) or bool(np.any(airspeed < 0.0))
        if bad_airspeed:
            raise ValueError("KinematicState.airspeed_mps must be finite and >= 0")
        set_(self, "airspeed_mps", airspeed)
        if self.omega_body_radps is not None:
            set_(
                self,
                "omega_body_radps",
                as_vec3(self.omega_body_radps, "KinematicState.omega_body_radps"),
            )
        batch = self.pos_ned_m.shape[:-1]
        for name, shape in (
            ("vel_ned_mps", self.vel_ned_mps.shape[:-1]),
            ("q_body_to_ned", self.q_body_to_ned.shape[:-1]),
            ("airspeed_mps", airspeed.shape),
        ):
            if shape != batch:
                raise ValueError(
                    f"KinematicState.{name}: batch shape {shape} differs from pos_ned_m's {batch}"
                )

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading (vehicle) shape; () for a single vehicle."""
        return tuple(self.pos_ned_m.shape[:-1])

    @functools.cached_property
    def dcm_body_to_ned(self) -> FloatArray:
        """Rotation matrix (..., 3, 3) of ``q_body_to_ned``; computed once per state."""
        return quat_to_dcm(self.q_body_to_ned)

    @functools.cached_property
    def euler_rad(self) -> FloatArray:
        """3-2-1 Euler angles ``[roll, pitch, yaw]`` (..., 3) in rad; computed once per state."""
        if self.pos_ned_m.ndim == 1:
            return np.array(self.euler_single_rad)
        return np.stack(dcm_to_euler(self.dcm_body_to_ned), axis=-1)

    @staticmethod
    def from_scalar(k: ScalarKinematics) -> KinematicState:
        """The unbatched `KinematicState` of `ScalarKinematics`."""
        return KinematicState(
            pos_ned_m=np.array(k.pos_ned_m),
            vel_ned_mps=np.array(k.vel_ned_mps),
            q_body_to_ned=np.array(k.q_body_to_ned),
            airspeed_mps=np.asarray(k.airspeed_mps, dtype=np.float64),
            omega_body_radps=None if k.omega_body_radps is None else np.array(k.omega_body_radps),
        )

    def scalar(self) -> ScalarKinematics:
        """This (unbatched) state as `ScalarKinematics` floats."""
        if self.pos_ned_m.ndim != 1:
            raise ValueError(f"scalar: a batch of shape {self.batch_shape}")
        return scalar_of(self)

    @functools.cached_property
    def euler_single_rad(self) -> Vec3:
        """`euler_rad` of a single vehicle as three floats ``(roll, pitch, yaw)``, rad."""
        if self.pos_ned_m.ndim != 1:
            raise ValueError(f"euler_single_rad: a batch of shape {self.batch_shape}")
        return euler_from_unit_quat(*unit_quat(*self.q_body_to_ned.tolist()))


def check_dt(dt_s: float) -> None:
    if not math.isfinite(dt_s) or dt_s < 0.0:
        raise ValueError(f"dt_s must be finite and >= 0, got {dt_s}")


def norm3(a: Vec3) -> float:
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


class ScalarKinematics(NamedTuple):
    """One vehicle's `KinematicState` as plain floats: the daemon's per-cycle representation.

    The fields of `KinematicState` (``q_body_to_ned`` unit, ``w >= 0``), plus ``euler_rad``, its
    3-2-1 angles (roll, pitch, yaw). Build it with `scalar_kinematics` (checked) or
    `KinematicState.scalar`; `KinematicState.from_scalar` goes back.
    """

    pos_ned_m: Vec3
    vel_ned_mps: Vec3
    q_body_to_ned: tuple[float, float, float, float]
    airspeed_mps: float
    omega_body_radps: Vec3 | None
    euler_rad: Vec3


def scalar_kinematics(
    pos_ned_m: Vec3,
    vel_ned_mps: Vec3,
    q_body_to_ned: tuple[float, float, float, float],
    airspeed_mps: float,
    omega_body_radps: Vec3 | None,
) -> ScalarKinematics:
    """Checked `ScalarKinematics` (the checks of `KinematicState`, same ValueErrors)."""
    p, v, w = pos_ned_m, vel_ned_mps, omega_body_radps
    if not (math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])):
        raise ValueError("KinematicState.pos_ned_m: every entry must be finite")
    if not (math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])):
        raise ValueError("KinematicState.vel_ned_mps: every entry must be finite")
    try:
        qu = unit_quat(*q_body_to_ned)
    except ValueError as exc:
        raise ValueError(f"KinematicState.q_body_to_ned: {exc}") from None
    if not (math.isfinite(airspeed_mps) and airspeed_mps >= 0.0):
        raise ValueError("KinematicState.airspeed_mps must be finite and >= 0")
    if w is not None and not (math.isfinite(w[0]) and math.isfinite(w[1]) and math.isfinite(w[2])):
        raise ValueError("KinematicState.omega_body_radps: every entry must be finite")
    return ScalarKinematics(
        (float(p[0]), float(p[1]), float(p[2])),
        (float(v[0]), float(v[1]), float(v[2])),
        qu,
        float(airspeed_mps),
        None if w is None else (float(w[0]), float(w[1]), float(w[2])),
        euler_from_unit_quat(*qu),
    )


def scalar_of(k: KinematicState) -> ScalarKinematics:
    """An (already checked) unbatched `KinematicState` as `ScalarKinematics`."""
    p0, p1, p2 = k.pos_ned_m.tolist()
    v0, v1, v2 = k.vel_ned_mps.tolist()
    w, x, y, z = k.q_body_to_ned.tolist()
    omega: Vec3 | None = None
    if k.omega_body_radps is not None:
        o0, o1, o2 = k.omega_body_radps.tolist()
        omega = (o0, o1, o2)
    return ScalarKinematics(
        (p0, p1, p2), (v0, v1, v2), (w, x, y, z), float(k.airspeed_mps), omega, k.euler_single_rad
    )
