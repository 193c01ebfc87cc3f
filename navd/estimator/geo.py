"""WGS84 geodesy: geodetic <-> ECEF <-> a local East-North-Up plane, and course conventions.

Exact WGS84 through ECEF, not a flat earth: round trips in a frame 100 km wide stay well under a
millimetre. Degrees, metres above the ellipsoid (NMEA's heights above sea level differ by a
geoid separation that is constant over a frame), ENU metres. Every function takes scalars or
numpy arrays and returns the same kind; scalars take a pure-``math`` path with the same
formulas (~2.6 us against numpy's ~10 us per call, within 1e-6 m of it: tests/test_geo.py).
"""

from __future__ import annotations

import math

import numpy as np

#: WGS84 semi-major axis (m)
A: float = 6378137.0
#: WGS84 flattening
F: float = 1.0 / 298.257223563
#: semi-minor axis (m)
B: float = A * (1.0 - F)
#: first eccentricity squared
E2: float = F * (2.0 - F)
#: second eccentricity squared
EP2: float = E2 / (1.0 - E2)
#: how far (m) the car may be from the local plane's origin before the estimator moves the
#: origin under it (``LocalFrame.near``): at a distance d the plane's point is d^3 / 2R^2 off
#: the ground (1.5 mm at 5 km, 12 m at 100 km) and its north turned by the meridian
#: convergence (0.05 deg at 5 km). Past any scenario's extent (the RAV4 drive: 1.0 km)
REORIGIN_M: float = 5000.0


def _out(x):
    """Return a Python float for 0-d input, an ndarray otherwise."""
    x = np.asarray(x, dtype=np.float64)
    return float(x) if x.ndim == 0 else x


_SCALARS = (float, int, np.floating, np.integer)


def _scalars(*vals) -> bool:
    for v in vals:
        if not isinstance(v, _SCALARS) or isinstance(v, bool):
            return False
    return True


def _geodetic_to_ecef_s(lat: float, lon: float, alt: float) -> tuple[float, float, float]:
    phi, lam = math.radians(lat), math.radians(lon)
    sphi, cphi = math.sin(phi), math.cos(phi)
    n = A / math.sqrt(1.0 - E2 * sphi * sphi)
    return (n + alt) * cphi * math.cos(lam), (n + alt) * cphi * math.sin(lam), (n * (1.0 - E2) + alt) * sphi


def _ecef_to_geodetic_s(x: float, y: float, z: float) -> tuple[float, float, float]:
    """The scalar twin of ``ecef_to_geodetic`` (same iteration, same height forms)."""
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        return tuple(float(v) for v in ecef_to_geodetic(np.asarray(x), np.asarray(y), np.asarray(z)))
    p = math.hypot(x, y)
    lam = math.atan2(y, x)
    sin, cos, atan2 = math.sin, math.cos, math.atan2
    beta = atan2(z, (1.0 - F) * p)
    for _ in range(4):
        sb, cb = sin(beta), cos(beta)
        phi = atan2(z + EP2 * B * sb * sb * sb, p - E2 * A * cb * cb * cb)
        beta = atan2((1.0 - F) * sin(phi), cos(phi))
    sphi, cphi = sin(phi), cos(phi)
    n = A / math.sqrt(1.0 - E2 * sphi * sphi)
    if abs(cphi) > 0.7:
        h = p / (cphi if cphi != 0.0 else 1.0) - n
    else:
        h = z / (sphi if sphi != 0.0 else 1.0) - n * (1.0 - E2)
    return math.degrees(phi), math.degrees(lam), h


def latlon_of_enu(c, en, out):
    """The (lat, lon) degrees of points (east, north, up 0) of a local frame, for the state
    output: ``c`` the frame's constants (``LocalFrame.consts``), ``en`` the points (e0, n0, e1,
    n1, ...), written to ``out`` as (lat0, lon0, ...); NaN for a point that is not finite.

    ``LocalFrame.to_wgs84``'s scalar path without the height, as a kernel that
    ``navd.estimator.backends.jit`` compiles (well under 1 us for the state's two points,
    ~5 us through ``to_wgs84``). Compiled, ``math.hypot`` is the C library's, which can differ
    from CPython's in the last bit."""
    ox, oy, oz = c[0], c[1], c[2]
    r00, r01, r10, r11, r12, r20, r21, r22 = c[3], c[4], c[6], c[7], c[8], c[9], c[10], c[11]
    for i in range(len(en) // 2):
        e, n, u = en[2 * i], en[2 * i + 1], 0.0
        x = ox + r00 * e + r10 * n + r20 * u
        y = oy + r01 * e + r11 * n + r21 * u
        z = oz + r12 * n + r22 * u
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            out[2 * i] = math.nan
            out[2 * i + 1] = math.nan
            continue
        p = math.hypot(x, y)
        lam = math.atan2(y, x)
        beta = math.atan2(z, (1.0 - F) * p)
        phi = beta
        for _ in range(4):
            sb, cb = math.sin(beta), math.cos(beta)
            phi = math.atan2(z + EP2 * B * sb * sb * sb, p - E2 * A * cb * cb * cb)
            beta = math.atan2((1.0 - F) * math.sin(phi), math.cos(phi))
        out[2 * i] = math.degrees(phi)
        out[2 * i + 1] = math.degrees(lam)


def geodetic_to_ecef(lat, lon, alt=0.0):
    """WGS84 geodetic (deg, deg, m) to ECEF (x, y, z) in metres."""
    if _scalars(lat, lon, alt):
        return _geodetic_to_ecef_s(float(lat), float(lon), float(alt))
    phi = np.radians(np.asarray(lat, dtype=np.float64))
    lam = np.radians(np.asarray(lon, dtype=np.float64))
    h = np.asarray(alt, dtype=np.float64)
    sphi, cphi = np.sin(phi), np.cos(phi)
    n = A / np.sqrt(1.0 - E2 * sphi * sphi)  # prime-vertical radius of curvature
    x = (n + h) * cphi * np.cos(lam)
    y = (n + h) * cphi * np.sin(lam)
    z = (n * (1.0 - E2) + h) * sphi
    return _out(x), _out(y), _out(z)


def ecef_to_geodetic(x, y, z):
    """ECEF (m) to WGS84 geodetic (lat deg, lon deg, alt m).

    Bowring's parametric-latitude iteration: it converges cubically, so three passes reach
    1e-15 rad anywhere near the earth's surface; a fixed count keeps it vectorisable.
    """
    if _scalars(x, y, z):
        return _ecef_to_geodetic_s(float(x), float(y), float(z))
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    p = np.hypot(x, y)
    lam = np.arctan2(y, x)
    beta = np.arctan2(z, (1.0 - F) * p)  # initial parametric latitude
    for _ in range(4):
        sb, cb = np.sin(beta), np.cos(beta)
        phi = np.arctan2(z + EP2 * B * sb**3, p - E2 * A * cb**3)
        beta = np.arctan2((1.0 - F) * np.sin(phi), np.cos(phi))
    sphi, cphi = np.sin(phi), np.cos(phi)
    n = A / np.sqrt(1.0 - E2 * sphi * sphi)
    # Two forms of the height, each well conditioned on its side of 45 degrees of latitude.
    h = np.where(
        np.abs(cphi) > 0.7,
        p / np.where(cphi == 0.0, 1.0, cphi) - n,
        z / np.where(sphi == 0.0, 1.0, sphi) - n * (1.0 - E2),
    )
    return _out(np.degrees(phi)), _out(np.degrees(lam)), _out(h)


class LocalFrame:
    """A local East-North-Up tangent plane about the origin (lat0 deg, lon0 deg, alt0 m).

    x east, y north, z up, metres; the frame of navd's state (``navd.estimator.layout``).
    """

    __slots__ = ("lat0", "lon0", "alt0", "_o", "_r", "_os", "_rs", "consts")

    def __init__(self, lat0: float, lon0: float, alt0: float = 0.0):
        lat0, lon0, alt0 = float(lat0), float(lon0), float(alt0)
        if not (math.isfinite(lat0) and -90.0 <= lat0 <= 90.0):
            raise ValueError(f"LocalFrame: origin latitude {lat0!r} out of [-90, 90] deg")
        if not (math.isfinite(lon0) and -180.0 <= lon0 <= 360.0):
            raise ValueError(f"LocalFrame: origin longitude {lon0!r} out of [-180, 360] deg")
        if not math.isfinite(alt0):
            raise ValueError(f"LocalFrame: origin altitude {alt0!r} is not finite")
        self.lat0, self.lon0, self.alt0 = lat0, lon0, alt0
        self._o = np.array(geodetic_to_ecef(lat0, lon0, alt0))
        self._os = tuple(float(v) for v in self._o)
        sp, cp = math.sin(math.radians(lat0)), math.cos(math.radians(lat0))
        sl, cl = math.sin(math.radians(lon0)), math.cos(math.radians(lon0))
        # rows: the east, north and up unit vectors of the origin, in ECEF
        self._r = np.array(
            [
                [-sl, cl, 0.0],
                [-sp * cl, -sp * sl, cp],
                [cp * cl, cp * sl, sp],
            ]
        )
        self._rs = tuple(tuple(float(v) for v in row) for row in self._r)
        #: the origin (ECEF) and the rotation's rows, as ``latlon_of_enu`` takes them
        self.consts = np.concatenate([self._o, self._r.ravel()])

    def __repr__(self) -> str:
        return f"LocalFrame({self.lat0!r}, {self.lon0!r}, {self.alt0!r})"

    def to_enu(self, lat, lon, alt=0.0):
        """WGS84 (deg, deg, m) to (east, north, up) metres in this frame."""
        if _scalars(lat, lon, alt):
            x, y, z = _geodetic_to_ecef_s(float(lat), float(lon), float(alt))
            ox, oy, oz = self._os
            (r00, r01, _), (r10, r11, r12), (r20, r21, r22) = self._rs
            dx, dy, dz = x - ox, y - oy, z - oz
            return (r00 * dx + r01 * dy, r10 * dx + r11 * dy + r12 * dz, r20 * dx + r21 * dy + r22 * dz)
        x, y, z = geodetic_to_ecef(lat, lon, alt)
        # Subtract the origin before rotating: differences of ~6e6 m numbers lose nothing
        # here, while rotating first would.
        dx = np.asarray(x) - self._o[0]
        dy = np.asarray(y) - self._o[1]
        dz = np.asarray(z) - self._o[2]
        r = self._r
        e = r[0, 0] * dx + r[0, 1] * dy
        n = r[1, 0] * dx + r[1, 1] * dy + r[1, 2] * dz
        u = r[2, 0] * dx + r[2, 1] * dy + r[2, 2] * dz
        return _out(e), _out(n), _out(u)

    def to_wgs84(self, e, n, u=0.0):
        """(east, north, up) metres in this frame to WGS84 (lat deg, lon deg, alt m)."""
        if _scalars(e, n, u):
            e, n, u = float(e), float(n), float(u)
            ox, oy, oz = self._os
            (r00, r01, _), (r10, r11, r12), (r20, r21, r22) = self._rs
            return _ecef_to_geodetic_s(ox + r00 * e + r10 * n + r20 * u, oy + r01 * e + r11 * n + r21 * u,
                                       oz + r12 * n + r22 * u)
        e = np.asarray(e, dtype=np.float64)
        n = np.asarray(n, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        r = self._r  # orthonormal: the inverse is the transpose
        x = self._o[0] + r[0, 0] * e + r[1, 0] * n + r[2, 0] * u
        y = self._o[1] + r[0, 1] * e + r[1, 1] * n + r[2, 1] * u
        z = self._o[2] + r[1, 2] * n + r[2, 2] * u
        return ecef_to_geodetic(x, y, z)

    def to_dict(self) -> dict:
        """The origin as a plain mapping (for persisting it in the state directory)."""
        return {"lat0": self.lat0, "lon0": self.lon0, "alt0": self.alt0}

    @classmethod
    def from_dict(cls, d: dict) -> "LocalFrame":
        return cls(d["lat0"], d["lon0"], d.get("alt0", 0.0))

    def near(self, e: float, n: float, u: float) -> bool:
        """True while the surface point at (e, n, u) of this frame (``to_enu(lat, lon, 0.0)``
        of a fix) is within ``REORIGIN_M`` of the origin's surface point (a chord: an antipodal
        point, whose e and n are small, is far)."""
        h = u + self.alt0
        return e * e + n * n + h * h <= REORIGIN_M * REORIGIN_M

    def surface_latlon(self, e: float, n: float) -> tuple[float, float]:
        """The (lat, lon) degrees of the point at height 0 whose east and north in this frame
        are (e, n): the exact inverse of ``to_enu(lat, lon, 0.0)``'s (e, n), on the origin's
        side of the earth; NaN where no point of the ellipsoid has them (beyond its rim).

        ``to_wgs84(e, n)`` is the point at up 0, on the plane: d^2 / 2R above the ground at a
        distance d from the origin, which puts it d^3 / 2R^2 off horizontally (12 m at 100 km).
        Here the point is found on the line through (e, n) along the frame's up: the nearer
        root of x^2/A^2 + y^2/A^2 + z^2/B^2 = 1, in the form that keeps its digits when the
        point is near the ground (the small root as 2c / (-b - sqrt(b^2 - 4ac)))."""
        e, n = float(e), float(n)
        ox, oy, oz = self._os
        (r00, r01, _), (r10, r11, r12), (r20, r21, r22) = self._rs
        qx, qy, qz = ox + r00 * e + r10 * n, oy + r01 * e + r11 * n, oz + r12 * n
        ia, ib = 1.0 / (A * A), 1.0 / (B * B)
        qa = (r20 * r20 + r21 * r21) * ia + r22 * r22 * ib
        qb = 2.0 * ((qx * r20 + qy * r21) * ia + qz * r22 * ib)
        qc = (qx * qx + qy * qy) * ia + qz * qz * ib - 1.0
        disc = qb * qb - 4.0 * qa * qc
        if not (disc >= 0.0 and math.isfinite(disc)):
            return math.nan, math.nan
        t = -2.0 * qc / (qb + math.sqrt(disc)) if qb > 0.0 else (-qb + math.sqrt(disc)) / (2.0 * qa)
        lat, lon, _ = _ecef_to_geodetic_s(qx + t * r20, qy + t * r21, qz + t * r22)
        return lat, lon

    def moved_to(self, e: float, n: float) -> tuple["LocalFrame", np.ndarray]:
        """A frame whose origin is the ground point at (e, n) of this one (same ``alt0``), and
        the 2x2 Jacobian J of the new frame's (east, north) by this one's there: a point near
        it at p in this frame is at J (p - (e, n)) in the new one, to within ~s^2 d / R^2 for
        a point s from it, d from this origin (a nanometre for s = 30 m, d = 5 km).

        Why J: at the new origin its plane is the ground's tangent, so a ground step
        (a, b) along the new east and north is (E1 . (a E2 + b N2), N1 . (a E2 + b N2)) in this
        frame: M = [[E1.E2, E1.N2], [N1.E2, N1.N2]] and J = M^-1 (a rotation by the meridian
        convergence, squeezed by cos(d / R) along the direction to the old origin)."""
        lat, lon = self.surface_latlon(e, n)
        if not (math.isfinite(lat) and math.isfinite(lon)):
            raise ValueError(f"LocalFrame.moved_to: ({e!r}, {n!r}) m is beyond the ellipsoid's rim")
        new = LocalFrame(lat, lon, self.alt0)
        m = self._r[:2] @ new._r[:2].T
        return new, np.linalg.inv(m)


def wrap_angle(a):
    """Wrap an angle (rad) into [-pi, pi)."""
    if type(a) is float:
        # a fix's angle, one at a time: Python's float % is numpy's mod (fmod, then the
        # divisor's sign), the same bits at a tenth of the cost (tests/test_geo.py)
        return (a + math.pi) % (2.0 * math.pi) - math.pi
    return _out(np.mod(np.asarray(a, dtype=np.float64) + math.pi, 2.0 * math.pi) - math.pi)


def enu_course(track_deg_cw_north):
    """NMEA/gpsd track (degrees clockwise from true north) to an ENU angle (rad,
    counter-clockwise from east), wrapped into [-pi, pi)."""
    if type(track_deg_cw_north) is float:  # math.radians is x * (pi / 180), as np.radians
        return wrap_angle(math.pi / 2.0 - math.radians(track_deg_cw_north))
    return wrap_angle(math.pi / 2.0 - np.radians(np.asarray(track_deg_cw_north, dtype=np.float64)))


def track_from_enu(course_rad_ccw_east):
    """ENU angle (rad, counter-clockwise from east) to a track in degrees clockwise from
    true north, in [0, 360)."""
    deg = 90.0 - np.degrees(np.asarray(course_rad_ccw_east, dtype=np.float64))
    deg = np.mod(deg, 360.0)
    # np.mod can return 360.0 for tiny negative inputs; keep the half-open range
    return _out(np.where(deg >= 360.0, 0.0, deg))
