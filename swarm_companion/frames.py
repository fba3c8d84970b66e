"""Rotation and reference-frame helpers: DCM, quaternion, Euler 3-2-1, WGS-84 <-> local NED.

Conventions used everywhere in the package:

- Local frame: NED (x north, y east, z down), metres, at a stated `GeoOrigin`.
- Body frame: x forward, y right wing, z down.
- Quaternions are scalar first, ``[w, x, y, z]``; ``q_body_to_ned`` rotates a vector given
  in body axes into NED axes: ``v_ned = R(q) @ v_body``. Functions return the representative
  with ``w >= 0``.
- Euler angles are the aerospace 3-2-1 sequence: yaw ``psi`` about NED z, then pitch
  ``theta`` about the new y, then roll ``phi`` about the new x, so
  ``dcm_body_to_ned = Rz(yaw) @ Ry(pitch) @ Rx(roll)``. Radians.

Every function works on a single vehicle or on a batch: leading dimensions broadcast, the last
axis is the vector (3), quaternion (4) or matrix (3, 3) axis. Pure functions, no I/O.

Single-vehicle inputs (one quaternion, one matrix, scalar angles, one geodetic point) take a
scalar path written with the `math` module: the same formulas as the array path, without
numpy's per-call overhead on 3- and 4-element arrays (the daemon converts one vehicle at a
time, 50 times a second). Both paths agree to round-off; ``tests/test_hotpath.py`` checks it.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import pymap3d
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = [
    "FloatArray",
    "GeoOrigin",
    "dcm_to_euler",
    "dcm_to_quat",
    "euler_to_dcm",
    "euler_to_quat",
    "heading_dcm",
    "quat_conjugate",
    "quat_multiply",
    "quat_normalize",
    "quat_rotate",
    "quat_to_dcm",
    "quat_to_euler",
    "yaw_from_dcm",
]


# WGS-84 defining parameters (NIMA TR8350.2, 3rd ed., Table 3.1): semi-major axis and
# inverse flattening; the semi-minor axis follows.
WGS84_A_M = 6378137.0
WGS84_INV_F = 298.257223563
WGS84_B_M = WGS84_A_M * (1.0 - 1.0 / WGS84_INV_F)


def _as_vectors(x: ArrayLike, size: int, name: str) -> FloatArray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != size:
        raise ValueError(f"{name}: last axis must have length {size}, got shape {arr.shape}")
    return arr


def _as_dcm(x: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-2:] != (3, 3):
        raise ValueError(f"{name}: last two axes must be (3, 3), got shape {arr.shape}")
    return arr


def quat_normalize(q: ArrayLike) -> FloatArray:
    """Unit quaternion(s) ``[w, x, y, z]`` with ``w >= 0``.

    Raises ValueError when a quaternion is non-finite or has (near) zero norm: such an
    attitude carries no information and must be rejected where it enters, not guessed.
    """
    qa = _as_vectors(q, 4, "quaternion")
    if qa.shape == (4,):
        return np.array(unit_quat(*qa.tolist()))
    norm = np.sqrt(np.einsum("...i,...i->...", qa, qa))[..., None]
    if not (np.isfinite(norm).all() and (norm >= 1e-9).all()):
        raise ValueError("quaternion: every entry must be finite with a norm above 1e-9")
    return np.asarray(np.where(qa[..., :1] < 0.0, -qa, qa) / norm, dtype=np.float64)


def unit_quat(w: float, x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """Scalar `quat_normalize`: the unit quaternion ``(w, x, y, z)`` with ``w >= 0``.

    Raises the same ValueError as `quat_normalize` for a non-finite or (near) zero quaternion.
    """
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not (math.isfinite(norm) and norm >= 1e-9):
        raise ValueError("quaternion: every entry must be finite with a norm above 1e-9")
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    return (w / norm, x / norm, y / norm, z / norm)


def unit_quat_to_dcm_rows(
    w: float, x: float, y: float, z: float
) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]:
    """Rows of ``dcm_body_to_ned`` for a unit quaternion given as four floats (no checks)."""
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def euler_from_dcm_entries(
    m00: float, m01: float, m10: float, m11: float, m20: float, m21: float, m22: float
) -> tuple[float, float, float]:
    """Scalar `dcm_to_euler` from the seven matrix entries it needs: ``(roll, pitch, yaw)`` rad."""
    pitch = -math.asin(min(max(m20, -1.0), 1.0))
    if abs(m20) > 1.0 - 1e-12:
        return 0.0, pitch, math.atan2(-m01, m11)
    return math.atan2(m21, m22), pitch, math.atan2(m10, m00)


def euler_from_unit_quat(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """3-2-1 Euler angles ``(roll, pitch, yaw)`` rad of a unit quaternion given as floats.

    The same numbers as ``dcm_to_euler(quat_to_dcm(q))`` (it evaluates the same matrix
    entries), without building the matrix.
    """
    return euler_from_dcm_entries(
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    )


def euler_to_unit_quat(
    roll_rad: float, pitch_rad: float, yaw_rad: float
) -> tuple[float, float, float, float]:
    """Scalar `euler_to_quat`: ``(w, x, y, z)`` with ``w >= 0`` from 3-2-1 Euler angles."""
    cf, sf = math.cos(0.5 * roll_rad), math.sin(0.5 * roll_rad)
    ct, st = math.cos(0.5 * pitch_rad), math.sin(0.5 * pitch_rad)
    cp, sp = math.cos(0.5 * yaw_rad), math.sin(0.5 * yaw_rad)
    return unit_quat(
        cf * ct * cp + sf * st * sp,
        sf * ct * cp - cf * st * sp,
        cf * st * cp + sf * ct * sp,
        cf * ct * sp - sf * st * cp,
    )


def quat_conjugate(q: ArrayLike) -> FloatArray:
    """Conjugate ``[w, -x, -y, -z]``; the inverse rotation of a unit quaternion."""
    qa = _as_vectors(q, 4, "quaternion")
    return np.asarray(qa * np.array([1.0, -1.0, -1.0, -1.0]), dtype=np.float64)


def quat_multiply(q1: ArrayLike, q2: ArrayLike) -> FloatArray:
    """Hamilton product ``q1 ⊗ q2`` (apply ``q2`` first, then ``q1``), scalar first.

    ``quat_multiply(q_b_to_ned, q_c_to_b)`` is ``q_c_to_ned``.
    """
    a = _as_vectors(q1, 4, "q1")
    b = _as_vectors(q2, 4, "q2")
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_to_dcm(q_body_to_ned: ArrayLike) -> FloatArray:
    """Direction cosine matrix ``dcm_body_to_ned`` (..., 3, 3) of unit quaternion(s).

    The input is normalised first, so a slightly denormalised wire value is fine.
    """
    qa = _as_vectors(q_body_to_ned, 4, "quaternion")
    if qa.shape == (4,):
        return np.array(unit_quat_to_dcm_rows(*unit_quat(*qa.tolist())))
    q = quat_normalize(qa)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.empty((*q.shape[:-1], 3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - w * z)
    m[..., 0, 2] = 2 * (x * z + w * y)
    m[..., 1, 0] = 2 * (x * y + w * z)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - w * x)
    m[..., 2, 0] = 2 * (x * z - w * y)
    m[..., 2, 1] = 2 * (y * z + w * x)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def dcm_to_quat(dcm_body_to_ned: ArrayLike) -> FloatArray:
    """Unit quaternion(s) ``[w, x, y, z]``, ``w >= 0``, of rotation matrices (..., 3, 3).

    Uses Shepperd's branch on the largest of ``w², x², y², z²`` so it stays accurate near
    180° rotations.
    """
    m = _as_dcm(dcm_body_to_ned, "dcm_body_to_ned")
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    # 4·(w², x², y², z²) up to a common offset: pick the largest as the pivot.
    cand = np.stack([trace, m00, m11, m22], axis=-1)
    pivot = np.argmax(cand, axis=-1)
    r21_m12 = m[..., 2, 1] - m[..., 1, 2]
    r02_m20 = m[..., 0, 2] - m[..., 2, 0]
    r10_m01 = m[..., 1, 0] - m[..., 0, 1]
    r01_p10 = m[..., 0, 1] + m[..., 1, 0]
    r02_p20 = m[..., 0, 2] + m[..., 2, 0]
    r12_p21 = m[..., 1, 2] + m[..., 2, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        s0 = np.sqrt(np.maximum(1.0 + trace, 0.0)) * 2.0
        q0 = np.stack([0.25 * s0, r21_m12 / s0, r02_m20 / s0, r10_m01 / s0], -1)
        s1 = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 0.0)) * 2.0
        q1 = np.stack([r21_m12 / s1, 0.25 * s1, r01_p10 / s1, r02_p20 / s1], -1)
        s2 = np.sqrt(np.maximum(1.0 - m00 + m11 - m22, 0.0)) * 2.0
        q2 = np.stack([r02_m20 / s2, r01_p10 / s2, 0.25 * s2, r12_p21 / s2], -1)
        s3 = np.sqrt(np.maximum(1.0 - m00 - m11 + m22, 0.0)) * 2.0
        q3 = np.stack([r10_m01 / s3, r02_p20 / s3, r12_p21 / s3, 0.25 * s3], -1)
    choice = pivot[..., None]
    q = np.where(choice == 0, q0, np.where(choice == 1, q1, np.where(choice == 2, q2, q3)))
    return quat_normalize(q)


def euler_to_dcm(roll_rad: ArrayLike, pitch_rad: ArrayLike, yaw_rad: ArrayLike) -> FloatArray:
    """``dcm_body_to_ned = Rz(yaw) Ry(pitch) Rx(roll)`` (..., 3, 3) from 3-2-1 Euler angles."""
    phi, theta, psi = np.broadcast_arrays(
        np.asarray(roll_rad, dtype=np.float64),
        np.asarray(pitch_rad, dtype=np.float64),
        np.asarray(yaw_rad, dtype=np.float64),
    )
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(theta), np.sin(theta)
    cp, sp = np.cos(psi), np.sin(psi)
    return np.stack(
        [
            np.stack([ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp], -1),
            np.stack([ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp], -1),
            np.stack([-st, sf * ct, cf * ct], -1),
        ],
        axis=-2,
    )


def dcm_to_euler(dcm_body_to_ned: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """3-2-1 Euler angles ``(roll_rad, pitch_rad, yaw_rad)`` of rotation matrices.

    Roll and yaw are in (-pi, pi], pitch in [-pi/2, pi/2]. At pitch ±90° (gimbal lock) roll
    is reported as 0 and the whole rotation about the vertical goes to yaw.
    """
    m = _as_dcm(dcm_body_to_ned, "dcm_body_to_ned")
    if m.shape == (3, 3):
        (m00, m01, _), (m10, m11, _), (m20, m21, m22) = m.tolist()
        r, p, y = euler_from_dcm_entries(m00, m01, m10, m11, m20, m21, m22)
        return np.array(r), np.array(p), np.array(y)
    pitch = -np.arcsin(np.clip(m[..., 2, 0], -1.0, 1.0))
    locked = np.abs(m[..., 2, 0]) > 1.0 - 1e-12
    roll = np.where(locked, 0.0, np.arctan2(m[..., 2, 1], m[..., 2, 2]))
    # In gimbal lock m[0,1] = -sin(yaw - sign·roll) etc.; with roll 0 the yaw follows from row 0/1.
    yaw_locked = np.arctan2(-m[..., 0, 1], m[..., 1, 1])
    yaw = np.where(locked, yaw_locked, np.arctan2(m[..., 1, 0], m[..., 0, 0]))
    return (
        np.asarray(roll, dtype=np.float64),
        np.asarray(pitch, dtype=np.float64),
        np.asarray(yaw, dtype=np.float64),
    )


def euler_to_quat(roll_rad: ArrayLike, pitch_rad: ArrayLike, yaw_rad: ArrayLike) -> FloatArray:
    """``q_body_to_ned`` ``[w, x, y, z]`` (w >= 0) from 3-2-1 Euler angles in radians."""
    r = np.asarray(roll_rad, dtype=np.float64)
    p = np.asarray(pitch_rad, dtype=np.float64)
    y = np.asarray(yaw_rad, dtype=np.float64)
    if r.ndim == 0 and p.ndim == 0 and y.ndim == 0:
        return np.array(euler_to_unit_quat(float(r), float(p), float(y)))
    phi, theta, psi = np.broadcast_arrays(
        np.asarray(roll_rad, dtype=np.float64) * 0.5,
        np.asarray(pitch_rad, dtype=np.float64) * 0.5,
        np.asarray(yaw_rad, dtype=np.float64) * 0.5,
    )
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(theta), np.sin(theta)
    cp, sp = np.cos(psi), np.sin(psi)
    q = np.stack(
        [
            cf * ct * cp + sf * st * sp,
            sf * ct * cp - cf * st * sp,
            cf * st * cp + sf * ct * sp,
            cf * ct * sp - sf * st * cp,
        ],
        axis=-1,
    )
    return quat_normalize(q)


def quat_to_euler(q_body_to_ned: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """3-2-1 Euler angles ``(roll_rad, pitch_rad, yaw_rad)`` of ``q_body_to_ned``."""
    return dcm_to_euler(quat_to_dcm(q_body_to_ned))


def quat_rotate(q_body_to_ned: ArrayLike, v_body: ArrayLike) -> FloatArray:
    """Rotate body-axis vector(s) into NED: ``R(q) @ v``; shapes (...,4) and (...,3) broadcast."""
    dcm = quat_to_dcm(q_body_to_ned)
    v = _as_vectors(v_body, 3, "v_body")
    return np.asarray(np.einsum("...ij,...j->...i", dcm, v), dtype=np.float64)


def yaw_from_dcm(dcm_body_to_ned: ArrayLike) -> FloatArray:
    """Heading (yaw) in radians, (-pi, pi], of the body x axis projected on the level plane.

    Straight up or down (no horizontal projection) gives the 3-2-1 gimbal-lock yaw, so the
    result is always finite.
    """
    return dcm_to_euler(dcm_body_to_ned)[2]


def heading_dcm(yaw_rad: ArrayLike) -> FloatArray:
    """Heading-only (level) frame ``Rz(yaw)`` (..., 3, 3): x along the heading, z down.

    Rotates a vector given in the level heading frame into NED; roll and pitch are ignored.
    """
    psi = np.asarray(yaw_rad, dtype=np.float64)
    if psi.ndim == 0:
        cy, sy = math.cos(float(psi)), math.sin(float(psi))
        return np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    c, s = np.cos(psi), np.sin(psi)
    zero, one = np.zeros_like(psi), np.ones_like(psi)
    return np.stack(
        [np.stack([c, -s, zero], -1), np.stack([s, c, zero], -1), np.stack([zero, zero, one], -1)],
        axis=-2,
    )


@dataclass(frozen=True)
class GeoOrigin:
    """The swarm's local NED origin on the WGS-84 ellipsoid, and conversions to and from it.

    ``lat_deg``/``lon_deg`` are geodetic degrees; ``alt_m`` is a height in metres of the same
    kind as the heights passed to `to_ned` (ellipsoidal for exactness; MAVLink AMSL heights
    work too as long as every vehicle uses the same kind, since the geoid undulation is nearly
    constant over a formation). Conversions use pymap3d's exact ellipsoidal transforms
    (no flat-earth approximation), vectorised over arrays. A single point (scalar latitude,
    longitude and altitude) takes `to_ned`'s scalar path: the same exact transform, WGS-84
    geodetic -> ECEF -> NED rotation at the origin, written with `math` and with the origin's
    ECEF position and rotation cached; it agrees with pymap3d to round-off (~1e-9 m at 10 km).
    """

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"GeoOrigin.{name} must be finite, got {getattr(self, name)!r}")
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f"GeoOrigin.lat_deg must be in [-90, 90], got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 360.0:
            raise ValueError(f"GeoOrigin.lon_deg must be in [-180, 360], got {self.lon_deg}")

    @functools.cached_property
    def _ned_basis(self) -> tuple[tuple[float, float, float], tuple[float, ...]]:
        """The origin's ECEF position (m) and the ECEF -> NED rotation rows (flattened)."""
        lat, lon = math.radians(self.lat_deg), math.radians(self.lon_deg)
        sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
        rot = (-sl * co, -sl * so, cl, -so, co, 0.0, -cl * co, -cl * so, -sl)
        return _geodetic_to_ecef(lat, lon, self.alt_m), rot

    def to_ned(self, lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike) -> FloatArray:
        """Geodetic position(s) -> ``pos_ned_m`` (..., 3) relative to this origin."""
        if isinstance(lat_deg, float | int) and isinstance(lon_deg, float | int):
            if isinstance(alt_m, float | int):
                return self._point_to_ned(float(lat_deg), float(lon_deg), float(alt_m))
        lat = np.asarray(lat_deg, dtype=np.float64)
        lon = np.asarray(lon_deg, dtype=np.float64)
        alt = np.asarray(alt_m, dtype=np.float64)
        if lat.ndim == 0 and lon.ndim == 0 and alt.ndim == 0:
            return self._point_to_ned(float(lat), float(lon), float(alt))
        if not (np.all(np.isfinite(lat)) and np.all(np.isfinite(lon)) and np.all(np.isfinite(alt))):
            raise ValueError("GeoOrigin.to_ned: lat_deg, lon_deg and alt_m must be finite")
        if np.any(np.abs(lat) > 90.0):
            raise ValueError("GeoOrigin.to_ned: lat_deg must be in [-90, 90]")
        n, e, d = pymap3d.geodetic2ned(lat, lon, alt, self.lat_deg, self.lon_deg, self.alt_m)
        return np.stack(np.broadcast_arrays(n, e, d), axis=-1).astype(np.float64)

    def _point_to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> FloatArray:
        return np.array(self.point_to_ned(lat_deg, lon_deg, alt_m))

    def point_to_ned(
        self, lat_deg: float, lon_deg: float, alt_m: float
    ) -> tuple[float, float, float]:
        """`to_ned` of one point as three floats (north, east, down), m."""
        if not (math.isfinite(lat_deg) and math.isfinite(lon_deg) and math.isfinite(alt_m)):
            raise ValueError("GeoOrigin.to_ned: lat_deg, lon_deg and alt_m must be finite")
        if abs(lat_deg) > 90.0:
            raise ValueError("GeoOrigin.to_ned: lat_deg must be in [-90, 90]")
        (x0, y0, z0), r = self._ned_basis
        x, y, z = _geodetic_to_ecef(math.radians(lat_deg), math.radians(lon_deg), alt_m)
        dx, dy, dz = x - x0, y - y0, z - z0
        return (
            r[0] * dx + r[1] * dy + r[2] * dz,
            r[3] * dx + r[4] * dy + r[5] * dz,
            r[6] * dx + r[7] * dy + r[8] * dz,
        )

    def point_to_geodetic(
        self, north_m: float, east_m: float, down_m: float
    ) -> tuple[float, float, float]:
        """`to_geodetic` of one point as three floats ``(lat_deg, lon_deg, alt_m)``.

        NED -> ECEF is the exact linear step; ECEF -> geodetic is Bowring's closed form
        refined twice by fixed-point iteration on the latitude, which makes it exact to
        round-off (sub-micrometre) below 20 km, without pymap3d's per-call cost on scalars.
        """
        if not (math.isfinite(north_m) and math.isfinite(east_m) and math.isfinite(down_m)):
            raise ValueError("GeoOrigin.to_geodetic: pos_ned_m must be finite")
        (x0, y0, z0), r = self._ned_basis
        # ECEF offset: the transpose of the ECEF -> NED rotation
        x = x0 + r[0] * north_m + r[3] * east_m + r[6] * down_m
        y = y0 + r[1] * north_m + r[4] * east_m + r[7] * down_m
        z = z0 + r[2] * north_m + r[5] * east_m + r[8] * down_m
        a, b = WGS84_A_M, WGS84_B_M
        e2 = 1.0 - (b / a) ** 2
        ep2 = e2 / (1.0 - e2)
        p = math.hypot(x, y)
        lon = math.atan2(y, x)
        th = math.atan2(z * a, p * b)
        lat = math.atan2(z + ep2 * b * math.sin(th) ** 3, p - e2 * a * math.cos(th) ** 3)
        h = 0.0
        for _ in range(3):
            s = math.sin(lat)
            n = a / math.sqrt(1.0 - e2 * s * s)
            h = p / math.cos(lat) - n if abs(lat) < 1.4 else z / s - n * (1.0 - e2)
            lat = math.atan2(z, p * (1.0 - e2 * n / (n + h)))
        s = math.sin(lat)
        n = a / math.sqrt(1.0 - e2 * s * s)
        h = p / math.cos(lat) - n if abs(lat) < 1.4 else z / s - n * (1.0 - e2)
        return math.degrees(lat), math.degrees(lon), h

    def to_geodetic(self, pos_ned_m: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``pos_ned_m`` (..., 3) relative to this origin -> ``(lat_deg, lon_deg, alt_m)``."""
        p = _as_vectors(pos_ned_m, 3, "pos_ned_m")
        if not np.all(np.isfinite(p)):
            raise ValueError("GeoOrigin.to_geodetic: pos_ned_m must be finite")
        lat, lon, alt = pymap3d.ned2geodetic(
            p[..., 0], p[..., 1], p[..., 2], self.lat_deg, self.lon_deg, self.alt_m
        )
        return (
            np.asarray(lat, dtype=np.float64),
            np.asarray(lon, dtype=np.float64),
            np.asarray(alt, dtype=np.float64),
        )


def _geodetic_to_ecef(lat_rad: float, lon_rad: float, alt_m: float) -> tuple[float, float, float]:
    """WGS-84 geodetic (rad, rad, m above the ellipsoid) -> ECEF (m), the closed form.

    ``N = a² / sqrt(a² cos²φ + b² sin²φ)`` is the prime-vertical radius of curvature;
    ``x = (N + h) cos φ cos λ``, ``y = (N + h) cos φ sin λ``, ``z = (N b²/a² + h) sin φ``.
    """
    a, b = WGS84_A_M, WGS84_B_M
    sl, cl = math.sin(lat_rad), math.cos(lat_rad)
    n = a * a / math.hypot(a * cl, b * sl)
    return (
        (n + alt_m) * cl * math.cos(lon_rad),
        (n + alt_m) * cl * math.sin(lon_rad),
        (n * (b / a) ** 2 + alt_m) * sl,
    )
