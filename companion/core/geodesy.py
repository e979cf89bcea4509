"""Geodetic positions <-> a group's local NED frame (WGS 84).

Every autopilot reports LOCAL_POSITION_NED from its own EKF origin, which
lies wherever that vehicle got its first fix: metres to tens of metres from
the others'. A formation's outputs compare positions of different vehicles,
so they must share one frame: a geodetic origin for the whole group, into
which each vehicle's global position (GLOBAL_POSITION_INT, or its local
position plus its own origin) is converted.

The conversion goes through Earth-centred, Earth-fixed coordinates, exact
for any distance (no flat-Earth approximation), and back by Bowring's
closed-form latitude followed by one Newton refinement, which is exact to
well below a millimetre at any height a helicopter flies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

A_M = 6378137.0  # WGS 84 semi-major axis
F = 1.0 / 298.257223563  # WGS 84 flattening
E2 = F * (2.0 - F)  # first eccentricity squared
B_M = A_M * (1.0 - F)
EP2 = E2 / (1.0 - E2)  # second eccentricity squared


@dataclass(frozen=True)
class GeoPoint:
    """Latitude and longitude in degrees (WGS 84), altitude in metres (ellipsoid or AMSL, used consistently)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat_deg) and -90.0 <= self.lat_deg <= 90.0):
            raise ValueError(f"latitude {self.lat_deg} is outside -90..90 degrees")
        if not (math.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"longitude {self.lon_deg} is outside -180..180 degrees")
        if not math.isfinite(self.alt_m):
            raise ValueError(f"altitude {self.alt_m} is not finite")


def geodetic_to_ecef(p: GeoPoint) -> np.ndarray:
    lat, lon = math.radians(p.lat_deg), math.radians(p.lon_deg)
    s, c = math.sin(lat), math.cos(lat)
    n = A_M / math.sqrt(1.0 - E2 * s * s)
    return np.array(
        [(n + p.alt_m) * c * math.cos(lon), (n + p.alt_m) * c * math.sin(lon), (n * (1.0 - E2) + p.alt_m) * s]
    )


def ecef_to_geodetic(r: np.ndarray) -> GeoPoint:
    x, y, z = (float(v) for v in r)
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    # Bowring's formula for the latitude, then one Newton step on
    # p/cos(lat) - N - h = z/sin(lat) - N(1 - e^2) - h.
    theta = math.atan2(z * A_M, p * B_M)
    st, ct = math.sin(theta), math.cos(theta)
    lat = math.atan2(z + EP2 * B_M * st**3, p - E2 * A_M * ct**3)
    for _ in range(2):
        s = math.sin(lat)
        n = A_M / math.sqrt(1.0 - E2 * s * s)
        h = p / math.cos(lat) - n if abs(lat) < math.pi / 4 else z / s - n * (1.0 - E2)
        lat = math.atan2(z, p * (1.0 - E2 * n / (n + h)))
    s = math.sin(lat)
    n = A_M / math.sqrt(1.0 - E2 * s * s)
    h = p / math.cos(lat) - n if abs(lat) < math.pi / 4 else z / s - n * (1.0 - E2)
    return GeoPoint(math.degrees(lat), math.degrees(lon), h)


def _ecef_to_ned_matrix(origin: GeoPoint) -> np.ndarray:
    lat, lon = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    sl, cl = math.sin(lat), math.cos(lat)
    so, co = math.sin(lon), math.cos(lon)
    return np.array([[-sl * co, -sl * so, cl], [-so, co, 0.0], [-cl * co, -cl * so, -sl]])


class LocalFrame:
    """A local NED frame (north, east, down in metres) at a geodetic origin:
    the group frame every companion shares its state in."""

    def __init__(self, origin: GeoPoint) -> None:
        self.origin = origin
        self._r0 = geodetic_to_ecef(origin)
        self._rot = _ecef_to_ned_matrix(origin)

    def to_ned(self, p: GeoPoint) -> np.ndarray:
        """A geodetic position in this frame [m]."""
        return self._rot @ (geodetic_to_ecef(p) - self._r0)

    def to_geodetic(self, ned: np.ndarray) -> GeoPoint:
        return ecef_to_geodetic(self._r0 + self._rot.T @ np.asarray(ned, dtype=float))

    def rotate_to(self, other: LocalFrame, v_ned: np.ndarray) -> np.ndarray:
        """A vector (a velocity) of this frame expressed in ``other``'s
        axes: the two frames' north differ by the meridians' convergence,
        about 1e-5 rad per 100 m of east-west offset at mid latitudes."""
        return other._rot @ (self._rot.T @ np.asarray(v_ned, dtype=float))

    def transform_to(self, other: LocalFrame, ned: np.ndarray) -> np.ndarray:
        """A position of this frame in ``other`` (e.g. a vehicle's EKF frame
        to the group frame)."""
        return other._rot @ (self._r0 + self._rot.T @ np.asarray(ned, dtype=float) - other._r0)
