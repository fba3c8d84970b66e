"""Rotation helpers and WGS-84 <-> local NED against hand-worked values and round trips."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest
from numpy.testing import assert_allclose

from swarm_companion.frames import (
    GeoOrigin,
    dcm_to_euler,
    dcm_to_quat,
    euler_to_dcm,
    euler_to_quat,
    heading_dcm,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    quat_to_dcm,
    quat_to_euler,
    yaw_from_dcm,
)


def test_yaw_90_maps_body_forward_to_east() -> None:
    q = euler_to_quat(0.0, 0.0, math.pi / 2)
    assert_allclose(q, [math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)], atol=1e-15)
    assert_allclose(quat_rotate(q, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-15)
    # body right wing then points south
    assert_allclose(quat_rotate(q, [0.0, 1.0, 0.0]), [-1.0, 0.0, 0.0], atol=1e-15)


def test_roll_30_right_wing_goes_down() -> None:
    dcm = euler_to_dcm(math.radians(30.0), 0.0, 0.0)
    # right wing [0,1,0] -> [0, cos30, sin30]: z down positive, the right wing drops
    assert_allclose(dcm @ np.array([0.0, 1.0, 0.0]), [0.0, math.cos(math.pi / 6), 0.5], atol=1e-15)


def test_pitch_10_nose_goes_up() -> None:
    dcm = euler_to_dcm(0.0, math.radians(10.0), 0.0)
    nose = dcm @ np.array([1.0, 0.0, 0.0])
    assert_allclose(
        nose, [math.cos(math.radians(10)), 0.0, -math.sin(math.radians(10))], atol=1e-15
    )


def test_dcm_quat_euler_round_trip_vectorised() -> None:
    rng = np.random.default_rng(7)
    n = 500
    roll = rng.uniform(-math.pi, math.pi, n)
    pitch = rng.uniform(-1.5, 1.5, n)
    yaw = rng.uniform(-math.pi, math.pi, n)
    dcm = euler_to_dcm(roll, pitch, yaw)
    assert dcm.shape == (n, 3, 3)
    assert_allclose(
        np.einsum("nij,nkj->nik", dcm, dcm), np.broadcast_to(np.eye(3), (n, 3, 3)), atol=1e-12
    )
    q = dcm_to_quat(dcm)
    assert q.shape == (n, 4)
    assert np.all(q[:, 0] >= 0.0)
    assert_allclose(q, euler_to_quat(roll, pitch, yaw), atol=1e-12)
    assert_allclose(quat_to_dcm(q), dcm, atol=1e-12)
    r2, p2, y2 = quat_to_euler(q)
    assert_allclose(r2, roll, atol=1e-9)
    assert_allclose(p2, pitch, atol=1e-9)
    assert_allclose(y2, yaw, atol=1e-9)


def test_dcm_to_quat_near_180_degrees_each_branch() -> None:
    for axis in np.eye(3):
        angle = math.pi - 1e-9
        q_ref = np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])
        assert_allclose(dcm_to_quat(quat_to_dcm(q_ref)), q_ref, atol=1e-9)


def test_quat_multiply_composes_like_matrices() -> None:
    qa = euler_to_quat(0.3, -0.2, 1.1)
    qb = euler_to_quat(-0.7, 0.4, -2.0)
    assert_allclose(
        quat_to_dcm(quat_multiply(qa, qb)), quat_to_dcm(qa) @ quat_to_dcm(qb), atol=1e-14
    )
    ident = quat_multiply(qa, quat_conjugate(qa))
    assert_allclose(ident, [1.0, 0.0, 0.0, 0.0], atol=1e-15)


def test_quat_normalize_rejects_zero_and_nan() -> None:
    assert_allclose(quat_normalize([-2.0, 0.0, 0.0, 0.0]), [1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="norm"):
        quat_normalize([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        quat_normalize([1.0, math.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="length 4"):
        quat_normalize([1.0, 0.0, 0.0])


def test_gimbal_lock_is_finite_and_consistent() -> None:
    dcm = euler_to_dcm(0.4, math.pi / 2, 1.0)
    roll, pitch, yaw = dcm_to_euler(dcm)
    assert float(roll) == 0.0
    assert_allclose(pitch, math.pi / 2)
    assert_allclose(yaw, 1.0 - 0.4, atol=1e-7)
    assert_allclose(euler_to_dcm(roll, pitch, yaw), dcm, atol=1e-7)


def test_heading_dcm_ignores_bank_and_pitch() -> None:
    dcm = euler_to_dcm(math.radians(40.0), math.radians(15.0), math.radians(-120.0))
    yaw = yaw_from_dcm(dcm)
    assert_allclose(yaw, math.radians(-120.0))
    level = heading_dcm(yaw)
    assert_allclose(
        level @ np.array([-30.0, 30.0, 0.0]),
        [
            -30 * math.cos(math.radians(-120)) - 30 * math.sin(math.radians(-120)),
            -30 * math.sin(math.radians(-120)) + 30 * math.cos(math.radians(-120)),
            0.0,
        ],
        atol=1e-12,
    )
    assert heading_dcm(np.zeros(5)).shape == (5, 3, 3)


def test_geodetic_round_trip_mm_over_10km() -> None:
    origin = GeoOrigin(lat_deg=46.5, lon_deg=6.6, alt_m=400.0)
    rng = np.random.default_rng(3)
    pos = np.column_stack(
        [
            rng.uniform(-10_000, 10_000, 200),
            rng.uniform(-10_000, 10_000, 200),
            rng.uniform(-2000, 300, 200),
        ]
    )
    lat, lon, alt = origin.to_geodetic(pos)
    assert lat.shape == (200,)
    back = origin.to_ned(lat, lon, alt)
    assert back.shape == (200, 3)
    assert np.max(np.abs(back - pos)) < 1e-3


def test_geodetic_hand_values() -> None:
    origin = GeoOrigin(lat_deg=45.0, lon_deg=7.0, alt_m=100.0)
    assert_allclose(origin.to_ned(45.0, 7.0, 100.0), [0.0, 0.0, 0.0], atol=1e-9)
    # 0.01° of latitude at 45° is 1111.34 m on WGS-84 (meridian arc); the curvature drop
    # over 1.1 km is d ≈ n²/(2R) ≈ 0.097 m.
    ned = origin.to_ned(45.01, 7.0, 100.0)
    assert_allclose(ned[0], 1111.34, atol=0.01)
    assert_allclose(ned[1], 0.0, atol=1e-6)
    assert_allclose(ned[2], 0.097, atol=0.002)
    # 100 m straight up is 100 m negative down
    assert_allclose(origin.to_ned(45.0, 7.0, 200.0), [0.0, 0.0, -100.0], atol=1e-6)
    # agrees with pymap3d called directly, which is the reference implementation
    n, e, d = pymap3d.geodetic2ned(45.05, 7.08, 150.0, 45.0, 7.0, 100.0)
    assert_allclose(origin.to_ned(45.05, 7.08, 150.0), [n, e, d], atol=1e-9)


def test_geoorigin_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="lat_deg"):
        GeoOrigin(lat_deg=91.0, lon_deg=0.0)
    with pytest.raises(ValueError, match="alt_m"):
        GeoOrigin(lat_deg=0.0, lon_deg=0.0, alt_m=math.inf)
    origin = GeoOrigin(0.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        origin.to_ned(math.nan, 0.0, 0.0)
    with pytest.raises(ValueError, match="length 3"):
        origin.to_geodetic([1.0, 2.0])
