"""The scalar WGS-84 conversions of `GeoOrigin` against pymap3d (the maintained reference)."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest
from numpy.testing import assert_allclose

from swarm_companion.frames import GeoOrigin


def test_ned_geodetic_round_trip_matches_pymap3d_to_1mm_over_50km() -> None:
    rng = np.random.default_rng(3)
    for lat0, lon0, h0 in [(-35.363262, 149.165237, 584.0), (60.0, -20.0, 0.0), (0.1, 179.9, 10.0)]:
        g = GeoOrigin(lat0, lon0, h0)
        for n, e, d in rng.uniform([-50e3, -50e3, -10e3], [50e3, 50e3, 100.0], (200, 3)):
            lat, lon, h = g.point_to_geodetic(n, e, d)
            rlat, rlon, rh = pymap3d.ned2geodetic(n, e, d, lat0, lon0, h0)
            # 1e-8 deg of latitude is 1.1 mm
            assert_allclose([lat, lon], [rlat, rlon], rtol=0, atol=1e-8)
            assert_allclose(h, rh, rtol=0, atol=1e-3)
            back = g.point_to_ned(lat, lon, h)
            assert_allclose(back, [n, e, d], rtol=0, atol=1e-3)
            ref = pymap3d.geodetic2ned(lat, lon, h, lat0, lon0, h0)
            assert_allclose(back, ref, rtol=0, atol=1e-3)


def test_point_to_geodetic_names_a_non_finite_point() -> None:
    g = GeoOrigin(-35.0, 149.0, 0.0)
    with pytest.raises(ValueError, match="pos_ned_m must be finite"):
        g.point_to_geodetic(float("nan"), 0.0, 0.0)
