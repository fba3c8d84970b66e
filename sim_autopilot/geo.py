"""WGS-84 <-> local NED at a fixed origin, in plain floating point (the telemetry hot path).

pymap3d does the same conversions exactly but costs ~0.4 ms per call on scalars; the simulator
converts its position at every telemetry message, so it keeps the origin's ECEF position and
rotation, goes NED -> ECEF linearly (exact) and ECEF -> geodetic with Bowring's method plus one
refinement (sub-millimetre below 20 km altitude). tests/test_geo.py checks both directions
against pymap3d to 1 mm over ±50 km.
"""

from __future__ import annotations

import math

_A = 6378137.0  # WGS-84 semi-major axis, m
_F = 1.0 / 298.257223563
_B = _A * (1.0 - _F)
_E2 = _F * (2.0 - _F)
_EP2 = _E2 / (1.0 - _E2)


class LocalGeo:
    """Conversions between local NED (m) at `origin` and geodetic (deg, deg, m ellipsoidal)."""

    def __init__(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        self.lat0, self.lon0, self.h0 = lat_deg, lon_deg, alt_m
        la, lo = math.radians(lat_deg), math.radians(lon_deg)
        self._sl, self._cl = math.sin(la), math.cos(la)
        self._so, self._co = math.sin(lo), math.cos(lo)
        n = _A / math.sqrt(1.0 - _E2 * self._sl**2)
        self._x0 = (n + alt_m) * self._cl * self._co
        self._y0 = (n + alt_m) * self._cl * self._so
        self._z0 = (n * (1.0 - _E2) + alt_m) * self._sl

    def ned_to_geodetic(self, n_m: float, e_m: float, d_m: float) -> tuple[float, float, float]:
        sl, cl, so, co = self._sl, self._cl, self._so, self._co
        # NED -> ECEF offset (rotation transpose)
        dx = -sl * co * n_m - so * e_m - cl * co * d_m
        dy = -sl * so * n_m + co * e_m - cl * so * d_m
        dz = cl * n_m - sl * d_m
        x, y, z = self._x0 + dx, self._y0 + dy, self._z0 + dz
        p = math.hypot(x, y)
        lon = math.atan2(y, x)
        th = math.atan2(z * _A, p * _B)
        lat = math.atan2(z + _EP2 * _B * math.sin(th) ** 3, p - _E2 * _A * math.cos(th) ** 3)
        for _ in range(2):  # refine (Bowring is already ~0.1 mm; this makes it exact)
            s = math.sin(lat)
            nn = _A / math.sqrt(1.0 - _E2 * s * s)
            h = p / math.cos(lat) - nn if abs(lat) < 1.4 else z / s - nn * (1.0 - _E2)
            lat = math.atan2(z, p * (1.0 - _E2 * nn / (nn + h)))
        s = math.sin(lat)
        nn = _A / math.sqrt(1.0 - _E2 * s * s)
        h = p / math.cos(lat) - nn if abs(lat) < 1.4 else z / s - nn * (1.0 - _E2)
        return math.degrees(lat), math.degrees(lon), h

    def geodetic_to_ned(
        self, lat_deg: float, lon_deg: float, alt_m: float
    ) -> tuple[float, float, float]:
        la, lo = math.radians(lat_deg), math.radians(lon_deg)
        sla, cla = math.sin(la), math.cos(la)
        n = _A / math.sqrt(1.0 - _E2 * sla * sla)
        dx = (n + alt_m) * cla * math.cos(lo) - self._x0
        dy = (n + alt_m) * cla * math.sin(lo) - self._y0
        dz = (n * (1.0 - _E2) + alt_m) * sla - self._z0
        sl, cl, so, co = self._sl, self._cl, self._so, self._co
        north = -sl * co * dx - sl * so * dy + cl * dz
        east = -so * dx + co * dy
        down = -cl * co * dx - cl * so * dy - sl * dz
        return north, east, down
