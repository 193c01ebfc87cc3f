"""The simulated GNSS receiver: NMEA 0183 GGA, RMC, GST (and HDT with a dual antenna).

Fixes are of the antenna (lever arm from G in the body frame), valid on the 10 Hz UTC grid,
with white noise plus a first-order Gauss-Markov bias per axis, and emitted ``LATENCY`` s after
their time of validity (the time printed in the sentence).
"""

from __future__ import annotations

import math
import time

import numpy as np

from navd.gnss.sentences import nmea_checksum

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)

RATE = 10.0          # Hz
LATENCY = 0.100      # s, time of validity -> first sentence out
SIGMA_WHITE = 0.7    # m per horizontal axis
SIGMA_BIAS = 1.2     # m per horizontal axis, Gauss-Markov
TAU_BIAS = 60.0      # s
SIGMA_UP = 2.0       # m
SIGMA_VEL = 0.05     # m/s per axis
SIGMA_HDT = 0.15     # deg
#: the accuracy the receiver reports in GST (1 sigma, m), horizontal
REPORTED_STD = math.hypot(SIGMA_WHITE, SIGMA_BIAS)


def _geodetic_to_ecef(lat, lon, h):
    lat, lon = np.radians(lat), np.radians(lon)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return ((n + h) * np.cos(lat) * np.cos(lon), (n + h) * np.cos(lat) * np.sin(lon),
            (n * (1.0 - WGS84_E2) + h) * np.sin(lat))


def _enu_to_wgs84(e, n, u, lat0: float, lon0: float, h0: float):
    """Local ENU (m) about (lat0, lon0 deg, h0 m) -> (lat deg, lon deg, h m), exact WGS84
    (ECEF rotation, then an iterated geodetic latitude; error < 1e-9 deg near the ground)."""
    e, n, u = np.asarray(e, float), np.asarray(n, float), np.asarray(u, float)
    x0, y0, z0 = _geodetic_to_ecef(lat0, lon0, h0)
    la, lo = math.radians(lat0), math.radians(lon0)
    sl, cl, so, co = math.sin(la), math.cos(la), math.sin(lo), math.cos(lo)
    x = x0 - so * e - sl * co * n + cl * co * u
    y = y0 + co * e - sl * so * n + cl * so * u
    z = z0 + cl * n + sl * u
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    for _ in range(5):
        nn = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        h = p / np.cos(lat) - nn
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * nn / (nn + h)))
    nn = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    h = p / np.cos(lat) - nn
    return np.degrees(lat), np.degrees(lon), h


def _sentence(body: str) -> str:
    return f"${body}*{nmea_checksum(body):02X}"


def _hms(t: float) -> tuple[str, str]:
    """(hhmmss.ss, ddmmyy) of UTC epoch seconds t."""
    st = time.gmtime(math.floor(t + 1e-6))
    frac = t - math.floor(t + 1e-6)
    cs = int(round(frac * 100))
    return (f"{st.tm_hour:02d}{st.tm_min:02d}{st.tm_sec:02d}.{max(cs, 0):02d}",
            f"{st.tm_mday:02d}{st.tm_mon:02d}{st.tm_year % 100:02d}")


def _lat(lat: float) -> tuple[str, str]:
    a = abs(lat)
    d = int(a)
    return f"{d:02d}{(a - d) * 60:09.6f}", "N" if lat >= 0 else "S"


def _lon(lon: float) -> tuple[str, str]:
    a = abs(lon)
    d = int(a)
    return f"{d:03d}{(a - d) * 60:09.6f}", "E" if lon >= 0 else "W"


def gga(t: float, lat: float, lon: float, alt: float, quality: int, sats: int, hdop: float) -> str:
    hms, _ = _hms(t)
    if quality == 0:
        return _sentence(f"GPGGA,{hms},,,,,0,00,99.9,,M,,M,,")
    la, ns = _lat(lat)
    lo, ew = _lon(lon)
    # the altitude is above the ellipsoid here: geoid separation printed as 0.0
    return _sentence(f"GPGGA,{hms},{la},{ns},{lo},{ew},{quality},{sats:02d},{hdop:.1f},"
                     f"{alt:.2f},M,0.0,M,,")


def rmc(t: float, lat: float, lon: float, speed: float, track_deg: float | None, valid: bool) -> str:
    hms, date = _hms(t)
    if not valid:
        return _sentence(f"GPRMC,{hms},V,,,,,,,{date},,,N")
    la, ns = _lat(lat)
    lo, ew = _lon(lon)
    trk = "" if track_deg is None else f"{track_deg:.2f}"
    return _sentence(f"GPRMC,{hms},A,{la},{ns},{lo},{ew},{speed / 0.514444:.3f},{trk},{date},,,A")


def gst(t: float, std_lat: float, std_lon: float, std_alt: float) -> str:
    hms, _ = _hms(t)
    rms = math.hypot(std_lat, std_lon)
    return _sentence(f"GPGST,{hms},{rms:.2f},{std_lat:.2f},{std_lon:.2f},0.0,"
                     f"{std_lat:.2f},{std_lon:.2f},{std_alt:.2f}")


def hdt(heading_deg: float) -> str:
    return _sentence(f"GPHDT,{heading_deg % 360.0:.2f},T")


def gauss_markov(rng: np.random.Generator, n: int, sigma: float, tau: float, dt: float) -> np.ndarray:
    """n samples of a stationary first-order Gauss-Markov process (std sigma, time constant tau)."""
    phi = math.exp(-dt / tau)
    w = rng.standard_normal(n) * sigma * math.sqrt(1.0 - phi * phi)
    out = np.empty(n)
    b = rng.standard_normal() * sigma
    for i in range(n):
        b = phi * b + w[i]
        out[i] = b
    return out
