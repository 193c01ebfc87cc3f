"""One NMEA 0183 sentence: its checksum, and a parser per type (GGA, RMC, GSA, VTG, GST, HDT).

``navd.gnss.nmea`` frames and checks the lines and groups the sentences into epochs; this
module only reads fields, and raises ``Malformed`` for one it cannot read.
"""

from __future__ import annotations

import calendar
import math
from collections.abc import Callable

KNOT = 1852.0 / 3600.0  # m/s per knot

#: talker ids accepted (GPS, multi-GNSS, GLONASS, Galileo, BeiDou in both spellings, QZSS)
TALKERS = frozenset({"GP", "GN", "GL", "GA", "BD", "GB", "GQ"})
#: the sentence types that carry the epoch's UTC time; GSA, VTG and HDT belong to the epoch of
#: the last timed sentence before them
TIMED = frozenset({"GGA", "RMC", "GST"})


class Malformed(Exception):
    """A field that cannot be parsed (the parser counts it in counts['malformed'])."""


def _f(s: str) -> float:
    """A numeric field; empty means not given (nan)."""
    if s == "":
        return math.nan
    try:
        v = float(s)
    except ValueError:
        raise Malformed(s) from None
    if not math.isfinite(v):
        raise Malformed(s)
    return v


def _angle(value: str, hemi: str, deg_digits: int) -> float:
    """``ddmm.mmmm`` / ``dddmm.mmmm`` plus hemisphere to signed degrees (nan if empty)."""
    if value == "":
        return math.nan
    dot = value.find(".")
    if dot < 0:
        dot = len(value)
    if dot < 3 or dot > deg_digits + 2:
        raise Malformed(value)
    try:
        deg = int(value[: dot - 2])
        minutes = float(value[dot - 2 :])
    except ValueError:
        raise Malformed(value) from None
    if not 0.0 <= minutes < 60.0 or deg < 0:
        raise Malformed(value)
    v = deg + minutes / 60.0
    if hemi in ("S", "W"):
        v = -v
    elif hemi not in ("N", "E"):
        raise Malformed(hemi)
    return v


def time_of_day(s: str) -> float:
    """``hhmmss.sss`` to seconds of the UTC day."""
    if len(s) < 6 or not s[:6].isdigit():
        raise Malformed(s)
    hh, mm = int(s[0:2]), int(s[2:4])
    ss = _f(s[4:])
    if hh > 23 or mm > 59 or not 0.0 <= ss < 61.0:  # 60.x: a leap second
        raise Malformed(s)
    return hh * 3600.0 + mm * 60.0 + ss


def _date(s: str) -> float:
    """``ddmmyy`` to the UTC epoch seconds of that day's midnight."""
    if len(s) != 6 or not s.isdigit():
        raise Malformed(s)
    d, m, y = int(s[0:2]), int(s[2:4]), int(s[4:6])
    year = 2000 + y if y < 80 else 1900 + y
    if not (1 <= m <= 12 and 1 <= d <= 31):
        raise Malformed(s)
    try:
        return float(calendar.timegm((year, m, d, 0, 0, 0)))
    except (ValueError, OverflowError):
        raise Malformed(s) from None


def _fields(f: list[str], n: int, stype: str) -> Callable[[int], str]:
    """Field ``i`` of a sentence of at least ``n`` fields ("" past its end)."""
    if len(f) < n:
        raise Malformed(stype)
    return lambda i: f[i] if i < len(f) else ""


def _gga(f: list[str]) -> dict:
    g = _fields(f, 10, "GGA")
    q = g(6)
    return {
        "lat": _angle(g(2), g(3), 2),
        "lon": _angle(g(4), g(5), 3),
        "quality": int(q) if q.isdigit() else 0,
        "nsat": int(g(7)) if g(7).isdigit() else None,
        "hdop": _f(g(8)),
        "alt": _f(g(9)),
        "geoid_sep": _f(g(11)),
    }


def _rmc(f: list[str]) -> dict:
    g = _fields(f, 10, "RMC")
    status = g(2)
    if status not in ("A", "V"):
        raise Malformed(status)
    return {
        "valid": status == "A" and g(12) != "N",
        "lat": _angle(g(3), g(4), 2),
        "lon": _angle(g(5), g(6), 3),
        "speed": _f(g(7)) * KNOT,
        "track": _f(g(8)),
        "date": _date(g(9)) if g(9) else None,
    }


def _gsa(f: list[str]) -> dict:
    g = _fields(f, 18, "GSA")
    m = g(2)
    return {"mode": int(m) if m in ("1", "2", "3") else None,
            "pdop": _f(g(15)), "hdop": _f(g(16)), "vdop": _f(g(17))}


def _vtg(f: list[str]) -> dict:
    g = _fields(f, 8, "VTG")
    kmh = _f(g(7))
    return {"track": _f(g(1)),
            "speed": kmh / 3.6 if math.isfinite(kmh) else _f(g(5)) * KNOT,
            "valid": g(9) != "N"}


def _gst(f: list[str]) -> dict:
    g = _fields(f, 9, "GST")
    return {"std_lat": _f(g(6)), "std_lon": _f(g(7)), "std_alt": _f(g(8))}


def _hdt(f: list[str]) -> dict:
    g = _fields(f, 2, "HDT")
    return {"heading": _f(g(1))}


#: sentence type -> its parser (fields, the address first) -> values; other types (GSV, GLL,
#: TXT, ...) are counted as ignored
PARSERS: dict[str, Callable[[list[str]], dict]] = {
    "GGA": _gga, "RMC": _rmc, "GSA": _gsa, "VTG": _vtg, "GST": _gst, "HDT": _hdt,
}
SUPPORTED = frozenset(PARSERS)


def nmea_checksum(body: str) -> int:
    """NMEA 0183 checksum: XOR of the characters between ``$`` and ``*`` (exclusive)."""
    c = 0
    for ch in body.encode("ascii"):
        c ^= ch
    return c
