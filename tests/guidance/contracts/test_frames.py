"""Frames: known values, homes that differ, and the swarm/home NED rotation."""

import math

import numpy as np
import pymap3d
import pytest

from guidance.contracts.frames import GeoOrigin, NedRotation, global_to_swarm, local_to_swarm

A = 6378137.0  # WGS-84 semi-major axis (m)
E2 = 6.69437999014e-3  # first eccentricity squared


def test_known_values_at_the_equator():
    o = GeoOrigin(0.0, 0.0, 0.0)
    # East: one milli-degree of longitude at the equator is a * sin(dlon) on the tangent plane.
    n, e, d = global_to_swarm(0.0, 1e-3, 0.0, o)
    assert e == pytest.approx(A * math.sin(math.radians(1e-3)), abs=1e-3)  # 111.319 m
    assert n == pytest.approx(0.0, abs=1e-6)
    # North: one milli-degree of latitude is about the meridian radius a (1 - e^2) times the angle.
    n, e, d = global_to_swarm(1e-3, 0.0, 0.0, o)
    assert n == pytest.approx(A * (1 - E2) * math.radians(1e-3), abs=0.01)  # 110.574 m
    # Up is negative down.
    assert global_to_swarm(0.0, 0.0, 12.5, o)[2] == pytest.approx(-12.5, abs=1e-9)


def test_known_value_at_px4_home():
    o = GeoOrigin(47.397742, 8.545594, 488.0)
    # 100 m north and 50 m east of PX4 SITL's home, 10 m up, by pymap3d's own inverse.
    lat, lon, alt = pymap3d.ned2geodetic(100.0, 50.0, -10.0, o.lat_deg, o.lon_deg, o.alt_m)
    assert global_to_swarm(lat, lon, alt, o) == pytest.approx((100.0, 50.0, -10.0), abs=1e-6)
    # A hand check: at latitude 47.4 deg a degree of latitude is about 111.19 km.
    n, _, _ = global_to_swarm(o.lat_deg + 1e-3, o.lon_deg, o.alt_m, o)
    assert n == pytest.approx(111.19, abs=0.05)


def test_two_homes_same_true_position_same_swarm_position():
    o = GeoOrigin(47.397742, 8.545594, 488.0)
    truth = np.array([30.0, -20.0, -10.0])  # swarm frame
    lat, lon, alt = pymap3d.ned2geodetic(*truth, o.lat_deg, o.lon_deg, o.alt_m)
    # Two vehicles whose homes are 80 m apart and 1.5 m apart in height.
    homes = [pymap3d.ned2geodetic(-40.0, 10.0, 0.0, o.lat_deg, o.lon_deg, o.alt_m),
             pymap3d.ned2geodetic(40.0, 10.0, -1.5, o.lat_deg, o.lon_deg, o.alt_m)]
    got = []
    for h in homes:
        local = pymap3d.geodetic2ned(lat, lon, alt, *h)  # what the vehicle's LOCAL_POSITION_NED says
        got.append(local_to_swarm(local, *h, o))
        # and GLOBAL_POSITION_INT (same lat, lon, AMSL whatever the home) gives the same swarm point
        assert global_to_swarm(lat, lon, alt, o) == pytest.approx(tuple(truth), abs=1e-6)
    assert not np.allclose(pymap3d.geodetic2ned(lat, lon, alt, *homes[0]), pymap3d.geodetic2ned(lat, lon, alt, *homes[1]))
    np.testing.assert_allclose(got[0], truth, atol=1e-6)
    np.testing.assert_allclose(got[1], truth, atol=1e-6)


def test_ned_rotation_between_tangent_planes():
    o = GeoOrigin(47.397742, 8.545594, 488.0)
    same = NedRotation(o)
    assert same.to_vehicle(1.0, 2.0, 0.5) == pytest.approx((1.0, 2.0, 0.5), abs=1e-12)
    # A home 10 km east: the vertical tilts by b = 10 km / R = 1.57e-3 rad, and north turns by the
    # meridian convergence dlon sin(lat) = b tan(lat) = 1.71e-3 rad; together about hypot of the two.
    lat, lon, _ = pymap3d.ned2geodetic(0.0, 10_000.0, 0.0, o.lat_deg, o.lon_deg, o.alt_m)
    r = NedRotation(o, lat, lon)
    b = 10_000.0 / 6.371e6
    assert r.angle_rad == pytest.approx(math.hypot(b, b * math.tan(math.radians(o.lat_deg))), rel=0.02)
    v = np.array([2.0, 0.0, 0.0])
    out = np.array(r.to_vehicle(*v))
    assert np.linalg.norm(out) == pytest.approx(2.0, abs=1e-12)  # a rotation keeps speeds
    assert not np.allclose(out, v, atol=1e-4)  # and does rotate (north at the origin is not north 10 km east)
    assert r.to_swarm(*out) == pytest.approx(tuple(v), abs=1e-12)


def test_global_to_swarm_equals_pymap3d_over_a_wide_spread():
    """The scalar fast path is pymap3d's geodetic2ned, to 1e-6 m, near and 50 km away, both hemispheres."""
    from guidance.contracts.frames import geodetic_to_swarm

    rng = np.random.default_rng(7)
    for lat0, lon0, alt0 in ((47.397742, 8.545594, 488.0), (-33.9, 151.2, 0.0), (0.0, -179.9, 1200.0), (78.2, 15.6, 10.0)):
        origin = GeoOrigin(lat0, lon0, alt0)
        lat = lat0 + rng.uniform(-0.5, 0.5, 200)
        lon = lon0 + rng.uniform(-0.5, 0.5, 200)
        alt = alt0 + rng.uniform(-100.0, 500.0, 200)
        ref = geodetic_to_swarm(lat, lon, alt, origin)
        got = np.array([global_to_swarm(float(a), float(b), float(c), origin) for a, b, c in zip(lat, lon, alt)])
        assert np.abs(got - ref).max() < 1e-6
        assert all(isinstance(x, float) for x in global_to_swarm(float(lat[0]), float(lon[0]), float(alt[0]), origin))


def test_rotation_scalar_paths_equal_the_matrix():
    origin = GeoOrigin(47.397742, 8.545594, 488.0)
    r = NedRotation(origin, 47.9, 9.1)
    rng = np.random.default_rng(3)
    for v in rng.uniform(-12, 12, (50, 3)):
        assert np.allclose(r.to_vehicle(*v), r.m @ v, rtol=0, atol=1e-12)
        assert np.allclose(r.to_swarm(*v), r.m.T @ v, rtol=0, atol=1e-12)
