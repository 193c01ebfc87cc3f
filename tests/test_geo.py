"""navd.estimator.geo against known points: GeographicLib's CartConvert examples, the WGS84 radii of
curvature, and round trips."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navd.estimator import geo
from navd.estimator.geo import LocalFrame, enu_course, track_from_enu, wrap_angle


def test_ecef_known_point_geographiclib():
    # GeographicLib CartConvert(1) man page: "33.3 44.4 6000" -> "3816209.60 3737108.55 3485109.57"
    x, y, z = geo.geodetic_to_ecef(33.3, 44.4, 6000.0)
    assert x == pytest.approx(3816209.60, abs=0.01)
    assert y == pytest.approx(3737108.55, abs=0.01)
    assert z == pytest.approx(3485109.57, abs=0.01)


def test_enu_known_point_geographiclib():
    # CartConvert -l 33 44 20: "33.3 44.4 6000" -> "37288.97 33374.29 5783.64"
    f = LocalFrame(33.0, 44.0, 20.0)
    e, n, u = f.to_enu(33.3, 44.4, 6000.0)
    assert e == pytest.approx(37288.97, abs=0.01)
    assert n == pytest.approx(33374.29, abs=0.01)
    assert u == pytest.approx(5783.64, abs=0.01)


def test_ecef_axes():
    assert geo.geodetic_to_ecef(0.0, 0.0, 0.0) == pytest.approx((geo.A, 0.0, 0.0), abs=1e-6)
    assert geo.geodetic_to_ecef(90.0, 0.0, 0.0) == pytest.approx((0.0, 0.0, geo.B), abs=1e-6)
    assert geo.B == pytest.approx(6356752.314245, abs=1e-6)
    lat, lon, alt = geo.ecef_to_geodetic(0.0, 0.0, geo.B + 100.0)
    assert lat == pytest.approx(90.0, abs=1e-12) and alt == pytest.approx(100.0, abs=1e-6)


@pytest.mark.parametrize(
    "lat0, m_radius",
    [(0.0, 6335439.327), (90.0 - 1e-9, 6399593.626)],  # meridian radius a(1-e2), a/sqrt(1-e2)
)
def test_small_north_step_follows_meridian_radius(lat0, m_radius):
    f = LocalFrame(lat0 - 1e-4 if lat0 > 45 else lat0, 10.0)
    d = 1e-4  # degrees
    e, n, u = f.to_enu(f.lat0 + d, 10.0)
    assert n == pytest.approx(m_radius * math.radians(d), rel=1e-6)
    assert abs(e) < 1e-6


def test_east_step_follows_prime_vertical_radius():
    lat0 = 37.72
    f = LocalFrame(lat0, -122.47)
    sphi = math.sin(math.radians(lat0))
    n_radius = geo.A / math.sqrt(1 - geo.E2 * sphi**2)
    e, n, u = f.to_enu(lat0, -122.47 + 1e-4)
    assert e == pytest.approx(n_radius * math.cos(math.radians(lat0)) * math.radians(1e-4), rel=1e-6)


def test_round_trip_100km_vectorised():
    f = LocalFrame(37.72, -122.47, 30.0)
    rng = np.random.default_rng(1)
    e = rng.uniform(-100e3, 100e3, 2000)
    n = rng.uniform(-100e3, 100e3, 2000)
    u = rng.uniform(-200.0, 3000.0, 2000)
    lat, lon, alt = f.to_wgs84(e, n, u)
    assert isinstance(lat, np.ndarray) and lat.shape == (2000,)
    e2, n2, u2 = f.to_enu(lat, lon, alt)
    err = np.sqrt((e2 - e) ** 2 + (n2 - n) ** 2 + (u2 - u) ** 2)
    assert err.max() < 1e-3  # the brief: < 1 mm within 100 km
    assert err.max() < 1e-6  # what it actually does


@settings(max_examples=300, deadline=None)
@given(
    lat0=st.floats(-89.0, 89.0),
    lon0=st.floats(-180.0, 180.0),
    e=st.floats(-1e5, 1e5),
    n=st.floats(-1e5, 1e5),
    u=st.floats(-500.0, 9000.0),
)
def test_round_trip_anywhere(lat0, lon0, e, n, u):
    f = LocalFrame(lat0, lon0)
    lat, lon, alt = f.to_wgs84(e, n, u)
    assert isinstance(lat, float)
    e2, n2, u2 = f.to_enu(lat, lon, alt)
    assert math.dist((e, n, u), (e2, n2, u2)) < 1e-3


def test_origin_maps_to_zero_and_up_is_up():
    f = LocalFrame(-33.86, 151.21, 58.0)
    assert f.to_enu(-33.86, 151.21, 58.0) == pytest.approx((0, 0, 0), abs=1e-6)
    assert f.to_enu(-33.86, 151.21, 158.0)[2] == pytest.approx(100.0, abs=1e-6)
    assert f.to_wgs84(0.0, 0.0, 0.0) == pytest.approx((-33.86, 151.21, 58.0), abs=1e-9)


def test_origin_validation_and_dict():
    with pytest.raises(ValueError, match="latitude"):
        LocalFrame(91.0, 0.0)
    with pytest.raises(ValueError, match="longitude"):
        LocalFrame(0.0, float("nan"))
    f = LocalFrame(1.5, 2.5, 3.5)
    assert LocalFrame.from_dict(f.to_dict()).to_dict() == {"lat0": 1.5, "lon0": 2.5, "alt0": 3.5}


@pytest.mark.parametrize(
    "track, course",
    [(0.0, math.pi / 2), (90.0, 0.0), (180.0, -math.pi / 2), (270.0, -math.pi), (45.0, math.pi / 4),
     (359.0, math.radians(91.0))],
)
def test_enu_course(track, course):
    assert enu_course(track) == pytest.approx(course, abs=1e-12)
    assert track_from_enu(course) == pytest.approx(track % 360.0, abs=1e-9)


def test_scalar_angles_are_the_array_path_bit_for_bit():
    """``wrap_angle`` and ``enu_course`` of a Python float take math's path: the very numbers
    (sign of zero included) of numpy's, over every range a fix or a residual can hold, the
    far ones, the edges and the non-finite."""
    rng = np.random.default_rng(7)
    vals = np.concatenate([rng.uniform(-1e4, 1e4, 20000), rng.uniform(-10.0, 10.0, 20000),
                           [0.0, -0.0, math.pi, -math.pi, 2 * math.pi, 90.0, 180.0, 270.0, 360.0, 359.9999999,
                            1e300, -1e300, 5e-324, math.inf, -math.inf, math.nan]])
    for fn in (wrap_angle, enu_course):
        scalar = np.array([fn(float(v)) for v in vals.tolist()])
        with np.errstate(invalid="ignore"):  # inf % x is nan, and numpy says so
            array = fn(vals)
        assert np.array_equal(scalar, array, equal_nan=True)
        assert np.array_equal(np.signbit(scalar), np.signbit(array))
        assert type(fn(1.0)) is float


def test_course_vectorised_round_trip():
    t = np.linspace(0.0, 359.99, 1001)
    c = enu_course(t)
    assert np.all(c >= -math.pi) and np.all(c < math.pi)
    np.testing.assert_allclose(track_from_enu(c), t, atol=1e-9)


def _m_per_deg(lat: float) -> tuple[float, float]:
    """Metres per degree of latitude and of longitude at ``lat`` (an upper bound is enough)."""
    return 111_700.0, 111_700.0 * max(math.cos(math.radians(lat)), 1e-12)


@settings(max_examples=400, deadline=None)
@given(
    lat0=st.floats(-89.5, 89.5),
    lon0=st.floats(-180.0, 180.0),
    e=st.floats(-1e5, 1e5),
    n=st.floats(-1e5, 1e5),
    u=st.floats(-500.0, 9000.0),
)
def test_scalar_path_matches_the_array_path(lat0, lon0, e, n, u):
    """The pure-math scalar path against the numpy path (the exact formulas as arrays): within
    1e-6 m, both directions, anywhere within 100 km of any origin."""
    f = LocalFrame(lat0, lon0, 10.0)
    lat_s, lon_s, alt_s = f.to_wgs84(e, n, u)
    lat_a, lon_a, alt_a = (float(v[0]) for v in f.to_wgs84(np.array([e]), np.array([n]), np.array([u])))
    assert type(lat_s) is float and type(alt_s) is float
    my, mx = _m_per_deg(lat_a)
    assert abs(lat_s - lat_a) * my < 1e-6
    assert abs(math.remainder(lon_s - lon_a, 360.0)) * mx < 1e-6
    assert abs(alt_s - alt_a) < 1e-6
    es = f.to_enu(lat_s, lon_s, alt_s)
    ea = [float(v[0]) for v in f.to_enu(np.array([lat_s]), np.array([lon_s]), np.array([alt_s]))]
    assert math.dist(es, ea) < 1e-6
    assert math.dist(es, (e, n, u)) < 1e-3


def test_scalar_path_kinds_and_non_finite():
    f = LocalFrame(48.1, 11.5)
    # numpy scalars and ints take the scalar path and give Python floats
    for args in ((np.float64(100.0), np.float32(-50.0), 0), (100, -50, 0.0)):
        out = f.to_wgs84(*args)
        assert all(type(v) is float for v in out)
        assert out == pytest.approx(f.to_wgs84(100.0, -50.0, 0.0), abs=1e-9)
    assert all(type(v) is float for v in geo.geodetic_to_ecef(48, 11))
    lat, lon, alt = f.to_wgs84(math.nan, 0.0)
    assert math.isnan(lat) and math.isnan(alt)
    assert all(math.isnan(v) for v in f.to_enu(math.nan, 11.5))
    # a 0-d array stays on the array path (and still gives floats)
    assert all(type(v) is float for v in f.to_wgs84(np.array(1.0), np.array(2.0)))


@settings(max_examples=300, deadline=None)
@given(st.floats(-89.0, 89.0), st.floats(-180.0, 180.0), st.floats(-5e4, 5e4), st.floats(-5e4, 5e4),
       st.floats(-5e4, 5e4), st.floats(-5e4, 5e4))
def test_latlon_kernel_is_to_wgs84(lat0, lon0, e0, n0, e1, n1):
    """``latlon_of_enu`` (the state output's two points in one call): under CPython the very
    doubles of ``to_wgs84``; compiled (numba, aot) the same to rounding, far below a
    nanometre (the C library's hypot can differ from CPython's in the last bit)."""
    from navd.estimator.backends import select as kernels

    f = LocalFrame(lat0, lon0, 0.0)
    want = [v for e, n in ((e0, n0), (e1, n1)) for v in f.to_wgs84(e, n, 0.0)[:2]]
    out = [0.0] * 4
    geo.latlon_of_enu(f.consts.tolist(), [e0, n0, e1, n1], out)
    assert out == want
    for name in ("numba", "aot"):
        k = kernels.get_kernels(name)
        got = np.empty(4)
        k.latlon_of_enu(f.consts, np.array([e0, n0, e1, n1]), got)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_latlon_kernel_non_finite_points_are_nan():
    f = LocalFrame(48.0, 11.0, 500.0)
    out = [0.0] * 6
    geo.latlon_of_enu(f.consts.tolist(), [math.nan, 0.0, 10.0, 20.0, math.inf, 1.0], out)
    assert math.isnan(out[0]) and math.isnan(out[1]) and math.isnan(out[4]) and math.isnan(out[5])
    assert out[2:4] == list(f.to_wgs84(10.0, 20.0, 0.0)[:2])


def _ground(lat1, lon1, lat2, lon2) -> float:
    return math.dist(geo.geodetic_to_ecef(lat1, lon1, 0.0), geo.geodetic_to_ecef(lat2, lon2, 0.0))


@settings(max_examples=400, deadline=None)
@given(lat0=st.floats(-89.0, 89.0), lon0=st.floats(-180.0, 180.0), alt0=st.floats(-400.0, 5000.0),
       ang=st.floats(0.0, 1.25), az=st.floats(0.0, 2 * math.pi))
def test_surface_latlon_is_the_exact_inverse_of_a_fixs_east_north_at_any_distance(lat0, lon0, alt0, ang, az):
    """Up to 8,000 km (1.25 rad) from the origin: the ground point whose (e, n) these are is
    found within 1e-7 m; ``to_wgs84(e, n)`` (the plane's point) is d^3 / 2R^2 off (12 m at
    100 km)."""
    la, lo = math.radians(lat0), math.radians(lon0)
    lat = math.asin(math.sin(la) * math.cos(ang) + math.cos(la) * math.sin(ang) * math.cos(az))
    lon = lo + math.atan2(math.sin(az) * math.sin(ang) * math.cos(la), math.cos(ang) - math.sin(la) * math.sin(lat))
    lat, lon = math.degrees(lat), (math.degrees(lon) + 180.0) % 360.0 - 180.0
    f = LocalFrame(lat0, lon0, alt0)
    e, n, u = f.to_enu(lat, lon, 0.0)
    assert _ground(*f.surface_latlon(e, n), lat, lon) < 1e-7
    assert f.near(e, n, u) == (_ground(lat0, lon0, lat, lon) <= geo.REORIGIN_M)


def test_the_plane_point_drifts_off_the_ground_and_surface_latlon_does_not():
    """The measured size of the error the local origin's move bounds (issue 24, section 3)."""
    f = LocalFrame(47.0, 11.0)
    for d, plane_err in ((5e3, 0.0015), (1e5, 12.3), (1e6, 12100.0)):
        lat, lon, _ = LocalFrame(47.0, 11.0).to_wgs84(0.0, d)  # roughly d north (the plane's point)
        e, n, _ = f.to_enu(lat, lon, 0.0)
        plat, plon, _ = f.to_wgs84(e, n)
        assert _ground(plat, plon, lat, lon) == pytest.approx(plane_err, rel=0.1)
        assert _ground(*f.surface_latlon(e, n), lat, lon) < 1e-7


def test_antipode_is_far_and_beyond_the_rim_is_nan():
    f = LocalFrame(48.0, 11.0, 500.0)
    e, n, u = f.to_enu(-48.0, -169.0, 0.0)
    # e, n of 43 km (the ellipsoid's normal at 48 N misses the centre), the point 12,700 km away
    assert math.hypot(e, n) < 5.0e4 and not f.near(e, n, u)
    assert f.near(*f.to_enu(48.0, 11.0, 0.0))  # the ground under the origin (u = -alt0)
    assert all(math.isnan(v) for v in f.surface_latlon(7.0e6, 0.0))
    assert all(math.isnan(v) for v in f.surface_latlon(math.nan, 0.0))
    with pytest.raises(ValueError, match="rim"):
        f.moved_to(7.0e6, 0.0)


def test_moved_to_maps_nearby_points_through_its_jacobian():
    """Points within 30 m of the new origin: J (p - p_car) is their exact position in the new
    plane, 5 km and 1,000 km from the old origin, to within s^2 d / R^2 (moved_to's docstring:
    a nanometre and 22 um)."""
    f = LocalFrame(48.0, 11.0, 300.0)
    rng = np.random.default_rng(3)
    for car in ((3000.0, 4000.0), (-6.0e5, 8.0e5)):
        g, J = f.moved_to(*car)
        assert g.alt0 == 300.0
        assert g.to_enu(*f.surface_latlon(*car), 0.0)[:2] == pytest.approx((0.0, 0.0), abs=1e-6)
        for _ in range(50):
            p = np.array(car) + rng.uniform(-30.0, 30.0, 2)
            exact = g.to_enu(*f.surface_latlon(*p), 0.0)[:2]
            assert np.abs(J @ (p - car) - exact).max() < 30.0**2 * math.hypot(*car) / 6.37e6**2
