"""Geodetic <-> local NED conversions.

References: the WGS 84 radii of curvature (meridional M and prime vertical
N) for small offsets, where dN = (M + h) dlat and dE = (N + h) cos(lat) dlon
hold to second order; published ECEF coordinates of a point at the equator
and the pole; and round trips.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.geodesy import A_M, B_M, E2, GeoPoint, LocalFrame, ecef_to_geodetic, geodetic_to_ecef


def test_ecef_at_the_equator_and_the_pole():
    """On the equator at lon 0 the point is at x = a; at the pole at z = b."""
    assert np.allclose(geodetic_to_ecef(GeoPoint(0.0, 0.0, 0.0)), [A_M, 0.0, 0.0], atol=1e-9)
    assert np.allclose(geodetic_to_ecef(GeoPoint(90.0, 0.0, 100.0)), [0.0, 0.0, B_M + 100.0], atol=1e-6)
    assert np.allclose(geodetic_to_ecef(GeoPoint(0.0, 90.0, 0.0)), [0.0, A_M, 0.0], atol=1e-6)


@pytest.mark.parametrize("lat", [-89.9, -60.0, -1.0, 0.0, 30.0, 47.3977, 80.0, 89.99])
@pytest.mark.parametrize("alt", [-100.0, 0.0, 488.0, 10000.0])
def test_ecef_round_trip_is_exact_to_a_micrometre(lat, alt):
    p = GeoPoint(lat, 8.5456, alt)
    q = ecef_to_geodetic(geodetic_to_ecef(p))
    # 1e-11 deg of latitude is ~1 um on the ground.
    assert q.lat_deg == pytest.approx(p.lat_deg, abs=1e-11)
    assert q.lon_deg == pytest.approx(p.lon_deg, abs=1e-11)
    assert q.alt_m == pytest.approx(p.alt_m, abs=1e-6)


@pytest.mark.parametrize("lat", [0.0, 47.3977, 70.0])
def test_small_offsets_follow_the_radii_of_curvature(lat):
    origin = GeoPoint(lat, 8.5456, 488.0)
    frame = LocalFrame(origin)
    s = math.sin(math.radians(lat))
    m = A_M * (1 - E2) / (1 - E2 * s * s) ** 1.5
    n = A_M / math.sqrt(1 - E2 * s * s)
    d = 1e-5  # degrees: about 1.1 m
    ned = frame.to_ned(GeoPoint(lat + d, 8.5456 + d, 488.0 + 2.0))
    expect_n = (m + 488.0) * math.radians(d)
    expect_e = (n + 488.0) * math.cos(math.radians(lat)) * math.radians(d)
    # Second-order terms over ~1 m are below 1e-6 m; the Earth's curvature
    # lowers the offset point by ~|d|^2 / 2R, ~2e-7 m.
    assert ned[0] == pytest.approx(expect_n, abs=1e-5)
    assert ned[1] == pytest.approx(expect_e, abs=1e-5)
    assert ned[2] == pytest.approx(-2.0, abs=1e-5)


def test_frames_30_m_apart_agree_on_a_position():
    """Two vehicles' EKF origins 30 m apart: a point expressed in one frame
    and moved to the other is the same place."""
    group = LocalFrame(GeoPoint(47.3977, 8.5456, 488.0))
    ekf_origin = group.to_geodetic(np.array([20.0, -22.0, 1.5]))  # ~30 m away
    ekf = LocalFrame(ekf_origin)
    p_ekf = np.array([3.0, 4.0, -10.0])
    p_group = ekf.transform_to(group, p_ekf)
    assert np.allclose(p_group, group.to_ned(ekf.to_geodetic(p_ekf)), atol=1e-6)
    assert np.allclose(p_group, p_ekf + np.array([20.0, -22.0, 1.5]), atol=1e-3)  # nearly a pure shift at 30 m
    v = ekf.rotate_to(group, np.array([1.0, 0.0, 0.0]))
    assert np.linalg.norm(v) == pytest.approx(1.0, abs=1e-12) and abs(v[1]) < 1e-5


def test_bad_coordinates_are_refused():
    with pytest.raises(ValueError, match="latitude 91"):
        GeoPoint(91.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="longitude"):
        GeoPoint(0.0, float("nan"), 0.0)
