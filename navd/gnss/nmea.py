"""NMEA 0183 lines to one ``GnssFix`` per epoch: lines framed and checked, sentences grouped.

A receiver sends several sentences per epoch (u-blox: RMC, VTG, GGA, GSA, ...); the epoch goes
out when its expected set of types is in (``NmeaParser``), a timed sentence of another epoch
arrives or the input ends. Bad input never raises: each dropped line is counted by reason, and
an input without one valid sentence is said in a warning. Reading one sentence's fields is
``navd.gnss.sentences``'s job.
"""

from __future__ import annotations

import logging
import math
import re
from collections import Counter
from dataclasses import dataclass, field

from navd.estimator.geo import enu_course
from navd.estimator.inputs import DEFAULT_FIX_STD_M, GnssFix
from navd.gnss.sentences import PARSERS, SUPPORTED, TALKERS, TIMED, Malformed, nmea_checksum, time_of_day
from navd.textsafe import printable

log = logging.getLogger("navd.gnss.nmea")

_HEX = frozenset("0123456789ABCDEFabcdef")
LEARN_EPOCHS = 5  # epochs whose sentence types make the learned expected set
MAX_LINE = 200  # NMEA says 82; u-blox proprietary lines run longer, real ones never this long
#: lines without one valid sentence after which a stream is said (once) not to be NMEA
WARN_AFTER_LINES = 50
#: a line's end: CR LF, CR alone or LF alone
_EOL = re.compile(rb"\r\n?|\n")
_EOL_STR = re.compile("\r\n?|\n")


def split_lines(buf: bytes) -> tuple[list[bytes], bytes]:
    """The whole lines of ``buf`` (ended by CR, LF or CR LF; empty ones left out) and the rest,
    not yet ended: for a stream read in pieces, ``lines, buf = split_lines(buf + piece)``. A CR LF
    cut between two pieces gives an empty line, left out."""
    *lines, rest = _EOL.split(buf)
    return [ln for ln in lines if ln], rest


def iter_lines(fh, size: int = 1 << 16):
    """The lines of the binary file ``fh`` (CR, LF or CR LF), read ``size`` bytes at a time."""
    buf = b""
    while piece := fh.read(size):
        lines, buf = split_lines(buf + piece)
        yield from lines
    if buf:
        yield buf


@dataclass
class _Epoch:
    key: int  # UTC time of day in ms
    tod: float  # UTC time of day, s
    t_first: float
    t_last: float
    types: set = field(default_factory=set)
    gga: dict | None = None
    rmc: dict | None = None
    gsa: dict | None = None
    vtg: dict | None = None
    hdt: float | None = None
    gst: dict | None = None
    raw: list = field(default_factory=list)


class NmeaParser:
    """Combine NMEA 0183 sentences into one ``GnssFix`` per epoch.

    An epoch is complete when every type of the expected set is in (given, or learned from
    the previous full epochs: the first of a stream may start mid-way, so it does not teach),
    when a timed sentence of another epoch arrives, or at ``flush()`` (the end of a file).
    Lines end with CR, LF or CR LF (receivers send all three). An input without one valid
    sentence is said in a warning after ``WARN_AFTER_LINES`` lines of a stream, or at its end.

    Parameters
    ----------
    uere_m: user equivalent range error (m, 1 sigma) that turns HDOP into metres.
    default_std_m: per-axis horizontal 1-sigma (m) when the receiver gives no HDOP.
    stamp_latency_s: the receiver stamps its fixes this much after their true time of
        validity (s; the comma2k19 RAV4 u-blox: 0.1); subtracted from the sentence time.
    expected: the sentence types that make an epoch complete; ``None`` learns them.
    source: the ``GnssFix.source`` label.

    Attributes: ``counts`` (dropped lines by reason: ``non-ascii``, ``garbage``,
    ``truncated``, ``checksum``, ``talker``, ``malformed``, ``late``), ``ignored`` (valid but
    unused sentence types), ``accepted`` (parsed sentences by type), ``fixes`` (emitted).
    A fix's ``extra["t_arrival"]`` is the caller's clock when the epoch's last sentence came in.
    """

    def __init__(
        self,
        *,
        uere_m: float = 3.0,
        default_std_m: float = DEFAULT_FIX_STD_M,
        stamp_latency_s: float = 0.0,
        expected: set[str] | frozenset[str] | None = None,
        source: str = "nmea",
    ):
        if not (uere_m > 0 and default_std_m > 0 and math.isfinite(stamp_latency_s)):
            raise ValueError(
                f"NmeaParser: uere_m={uere_m!r} and default_std_m={default_std_m!r} must be > 0, "
                f"stamp_latency_s={stamp_latency_s!r} finite"
            )
        self.uere_m = float(uere_m)
        self.default_std_m = float(default_std_m)
        self.stamp_latency_s = float(stamp_latency_s)
        self._fixed_expected = frozenset(expected) if expected else None
        self._expected: frozenset[str] | None = self._fixed_expected
        self.source = source
        self.counts: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()
        self.accepted: Counter[str] = Counter()
        self.fixes = 0
        self._cur: _Epoch | None = None
        self._pending: list[tuple[str, list[str], float, str]] = []  # untimed, no open epoch
        self._emitted_key: int | None = None
        self._emitted_types: set[str] = set()
        self._history: list[frozenset[str]] = []  # types of the last full epochs
        self._n_epochs = 0
        self._date_s: float | None = None  # midnight of the last RMC date
        self._last_t: float | None = None  # UTC of the last emitted epoch (for rollover)
        self.lines = 0  # lines that were not blank
        self.sentences = 0  # of them, sentences (framing, checksum, talker right)
        #: what a warning calls the input (a file's path; None: the source label)
        self.name: str | None = None
        #: a stream warns after this many lines without a sentence (None: only at its end)
        self.warn_after: int | None = WARN_AFTER_LINES
        self._warned = False

    # -- input ------------------------------------------------------------------------------

    @property
    def dropped(self) -> int:
        """Total of lines dropped for any reason."""
        return sum(self.counts.values())

    def feed_line(self, line: str | bytes, t_arrival: float) -> list[GnssFix]:
        """Feed one line (with or without CR/LF); returns the fixes it completes (0, 1 or
        rarely 2). ``t_arrival``: the caller's clock (UTC epoch s) when the line came in."""
        parsed = self._split(line)
        if parsed is None:
            if self.lines == self.warn_after and not self.sentences:
                self.warn_if_no_sentence()
            return []
        self.sentences += 1
        talker_type, fields, text = parsed
        stype = talker_type[2:]
        if stype not in SUPPORTED:
            self.ignored[stype] += 1
            return []
        out: list[GnssFix] = []
        try:
            if stype in TIMED:
                tod = time_of_day(fields[1] if len(fields) > 1 else "")
                data = PARSERS[stype](fields)
                key = int(round(tod * 1000.0))
                if self._cur is not None and key != self._cur.key:
                    out += self._close()
                if self._cur is None:
                    if key == self._emitted_key:
                        # The epoch went out already (complete by the expected set): a
                        # repeat, or a type the set did not know. Too late to use.
                        self._emitted_types.add(stype)
                        self.counts["late"] += 1
                        return out
                    self._open(key, tod, t_arrival)
                self._add(stype, data, t_arrival, text)
            else:
                data = PARSERS[stype](fields)
                if self._cur is None:
                    self._pending.append((stype, data, t_arrival, text))
                    self.accepted[stype] += 1
                    return out
                self._add(stype, data, t_arrival, text)
        except Malformed:
            self.counts["malformed"] += 1
            return out
        if self._expected and self._cur is not None and self._expected <= self._cur.types:
            out += self._close()
        return out

    def feed_lines(self, lines, t_arrival: float = math.nan) -> list[GnssFix]:
        """Convenience: feed many lines with one arrival time; flushes at the end. An item may
        hold several lines (a file iterated by LF whose lines end in CR alone)."""
        name = getattr(lines, "name", None)  # an open file says its path
        if self.name is None and isinstance(name, str):
            self.name = name
        self.warn_after = None  # the whole input is here: say it at its end, with every line counted
        out: list[GnssFix] = []
        for item in lines:
            eol = _EOL if isinstance(item, (bytes, bytearray)) else _EOL_STR
            for ln in eol.split(item):
                out += self.feed_line(ln, t_arrival)
        self.warn_if_no_sentence()
        return out + self.flush()

    def flush(self) -> list[GnssFix]:
        """Emit the open epoch, if any (end of a file, or a source going quiet); warns if no
        line so far was a sentence."""
        if self.lines:
            self.warn_if_no_sentence()
        return self._close() if self._cur is not None else []

    def warn_if_no_sentence(self) -> bool:
        """Warn (once) that the input has not held one valid sentence, with the count of its
        lines by reason; True if it warned."""
        if self.sentences or self._warned:
            return False
        self._warned = True
        why = ", ".join(f"{k} {n}" for k, n in sorted(self.counts.items()))
        log.warning("%s: no valid NMEA sentence in %s: 0 fixes (the receiver's baud rate, or not NMEA?)",
                    printable(self.name or self.source),
                    f"{self.lines} lines ({why})" if self.lines else "it: empty")
        return True

    # -- lines ------------------------------------------------------------------------------

    def _split(self, line: str | bytes):
        if isinstance(line, (bytes, bytearray, memoryview)):
            try:
                line = bytes(line).decode("ascii")
            except UnicodeDecodeError:
                self.lines += 1
                self.counts["non-ascii"] += 1
                return None
        elif not line.isascii():
            self.lines += 1
            self.counts["non-ascii"] += 1
            return None
        text = line.strip()
        if not text:
            return None  # blank lines are not sentences and not errors
        self.lines += 1
        if len(text) > MAX_LINE or text[0] != "$" or not text.isprintable():
            self.counts["garbage"] += 1
            return None
        star = text.rfind("*")
        if star < 0 or len(text) - star - 1 < 2:
            self.counts["truncated"] += 1
            return None
        given = text[star + 1 :]
        if len(given) != 2 or not set(given) <= _HEX:
            self.counts["garbage"] += 1
            return None
        body = text[1:star]
        if nmea_checksum(body) != int(given, 16):
            self.counts["checksum"] += 1
            return None
        fields = body.split(",")
        addr = fields[0]
        if len(addr) != 5 or not addr.isalpha():
            self.counts["garbage"] += 1
            return None
        if addr[:2] not in TALKERS:
            self.counts["talker"] += 1
            return None
        return addr, fields, text

    # -- epochs -----------------------------------------------------------------------------

    def _open(self, key: int, tod: float, t_arrival: float) -> None:
        self._cur = _Epoch(key=key, tod=tod, t_first=t_arrival, t_last=t_arrival)
        pending, self._pending = self._pending, []
        for stype, data, t_arr, text in pending:
            self._add(stype, data, t_arr, text, count=False)

    def _add(self, stype: str, data: dict, t_arrival: float, text: str, count: bool = True) -> None:
        ep = self._cur
        assert ep is not None
        ep.types.add(stype)
        ep.t_last = t_arrival
        ep.raw.append(text)
        if stype == "GGA":
            ep.gga = data
        elif stype == "RMC":
            ep.rmc = data
        elif stype == "GSA":
            ep.gsa = data
        elif stype == "VTG":
            ep.vtg = data
        elif stype == "HDT":
            ep.hdt = data["heading"]
        elif stype == "GST":
            ep.gst = data
        if count:
            self.accepted[stype] += 1

    def _close(self) -> list[GnssFix]:
        ep = self._cur
        assert ep is not None
        self._cur = None
        if self._fixed_expected is None:
            # Learn from the epochs before this one, now that their late sentences are known;
            # never from the first of the stream (it may have started half-way). The union
            # over several epochs keeps an occasional missing type (GSA every 5th epoch, a
            # lost HDT) from shrinking the set, which would emit the next epochs before their
            # untimed sentences are in.
            if self._emitted_key is not None and self._n_epochs >= 2:
                self._history = (self._history + [frozenset(self._emitted_types)])[-LEARN_EPOCHS:]
                self._expected = frozenset().union(*self._history)
        self._n_epochs += 1
        self._emitted_key = ep.key
        self._emitted_types = set(ep.types)
        fix = self._build(ep)
        if fix is None:
            return []
        self.fixes += 1
        return [fix]

    def _utc(self, ep: _Epoch) -> float | None:
        """The epoch's UTC: its RMC date, else the last RMC date (rolling over at midnight),
        else the UTC day of its arrival time nearest to it; None without any."""
        if ep.rmc is not None and ep.rmc["date"] is not None:
            self._date_s = ep.rmc["date"]
            return self._date_s + ep.tod
        if self._date_s is not None:
            t = self._date_s + ep.tod
            if self._last_t is not None and t < self._last_t - 43200.0:
                # time of day went back by more than half a day: midnight passed
                self._date_s += 86400.0
                t += 86400.0
            return t
        ta = ep.t_last
        if not math.isfinite(ta):
            return None
        day = math.floor(ta / 86400.0) * 86400.0
        return min((day + k * 86400.0 + ep.tod for k in (-1, 0, 1)), key=lambda t: abs(t - ta))

    def _build(self, ep: _Epoch) -> GnssFix | None:
        utc = self._utc(ep)
        if utc is None:
            self.counts["no-date"] += 1
            return None
        self._last_t = utc
        gga, rmc = ep.gga, ep.rmc
        nan = math.nan
        lat = lon = alt = nan
        if gga is not None and math.isfinite(gga["lat"]) and math.isfinite(gga["lon"]):
            lat, lon, alt = gga["lat"], gga["lon"], gga["alt"]
        elif rmc is not None:
            lat, lon = rmc["lat"], rmc["lon"]
        mode = _mode(ep, alt, math.isfinite(lat) and math.isfinite(lon))
        hdop, std_e, std_n, std_from = _accuracy(ep, self.uere_m, self.default_std_m)
        speed, track = _motion(ep)
        heading = enu_course(ep.hdt) if ep.hdt is not None and math.isfinite(ep.hdt) else nan
        return GnssFix(
            t=utc - self.stamp_latency_s,
            lat=lat,
            lon=lon,
            alt=alt,
            std_east=std_e,
            std_north=std_n,
            speed=speed,
            course=enu_course(track) if math.isfinite(track) else nan,
            heading=heading,
            mode=mode,
            source=self.source,
            extra=_extra(ep, utc, hdop, std_from, track),
        )


def _mode(ep: _Epoch, alt: float, has_pos: bool) -> int:
    """GSA says it outright; else GGA quality / RMC status, 3D when there is a height; no
    position, a GGA quality of 0 or an RMC status V make it no fix."""
    gga, rmc, gsa = ep.gga, ep.rmc, ep.gsa
    if gsa is not None and gsa["mode"] is not None:
        mode = gsa["mode"]
    elif gga is not None:
        mode = 0 if gga["quality"] == 0 else (3 if math.isfinite(alt) else 2)
    else:
        mode = 2 if rmc is not None and rmc["valid"] else 1
    if gga is not None and gga["quality"] == 0:
        mode = min(mode, 1)
    if rmc is not None and not rmc["valid"]:
        mode = min(mode, 1)
    if not has_pos:
        mode = min(mode, 1)
    return mode


def _accuracy(ep: _Epoch, uere_m: float, default_std_m: float) -> tuple[float, float, float, str]:
    """(HDOP, std east, std north, where they came from). GST's standard deviations of latitude
    and longitude (m, 1 sigma) when present; otherwise HDOP, the ratio of the horizontal RMS
    error sqrt(s_e^2 + s_n^2) to the UERE, so each axis gets ``HDOP * uere_m / sqrt(2)``;
    without HDOP, ``default_std_m`` per axis."""
    gga, gsa, gst = ep.gga, ep.gsa, ep.gst
    hdop = math.nan
    if gsa is not None and math.isfinite(gsa["hdop"]):
        hdop = gsa["hdop"]
    elif gga is not None:
        hdop = gga["hdop"]
    if gst is not None and gst["std_lat"] > 0 and gst["std_lon"] > 0:
        # GST: the receiver's own 1-sigma errors, better than any DOP-based figure
        return hdop, gst["std_lon"], gst["std_lat"], "gst"
    if math.isfinite(hdop) and hdop > 0:
        std = hdop * uere_m / math.sqrt(2.0)
        return hdop, std, std, "hdop"
    return hdop, default_std_m, default_std_m, "default"


def _motion(ep: _Epoch) -> tuple[float, float]:
    """(speed m/s, track deg clockwise from north): RMC's, each replaced by a valid VTG's."""
    speed = track = math.nan
    if ep.rmc is not None:
        speed, track = ep.rmc["speed"], ep.rmc["track"]
    vtg = ep.vtg
    if vtg is not None and vtg["valid"]:
        if math.isfinite(vtg["speed"]):
            speed = vtg["speed"]
        if math.isfinite(vtg["track"]):
            track = vtg["track"]
    return speed, track


def _extra(ep: _Epoch, utc: float, hdop: float, std_from: str, track: float) -> dict:
    """What the fix carries beside its fields: arrival times, the raw sentences, DOPs, ..."""
    extra = {
        "t_arrival": ep.t_last,
        "t_arrival_first": ep.t_first,
        "utc": utc,
        "hdop": hdop,
        "std_from": std_from,
        "raw": "\r\n".join(ep.raw),
        "sentences": sorted(ep.types),
    }
    if ep.gga is not None:
        extra.update(quality=ep.gga["quality"], nsat=ep.gga["nsat"], geoid_sep=ep.gga["geoid_sep"])
    if ep.gsa is not None:
        extra.update(pdop=ep.gsa["pdop"], vdop=ep.gsa["vdop"])
    if ep.hdt is not None:
        extra["heading_deg"] = ep.hdt
    if math.isfinite(track):
        extra["track_deg"] = track
    return extra


def parse_file(path, t_arrival: float = math.nan, **kwargs) -> tuple[list[GnssFix], NmeaParser]:
    """Parse a whole NMEA file; returns the fixes and the parser (for its counters).

    A file has no arrival times: ``t_arrival`` (nan by default, so that no "stale" check
    fires on a replay) is only needed to date a file of GGA without any RMC."""
    parser = NmeaParser(**kwargs)
    parser.name = str(path)
    with open(path, "rb") as fh:
        fixes = parser.feed_lines(iter_lines(fh), t_arrival)
    return fixes, parser
