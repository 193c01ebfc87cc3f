"""A GNSS source reading gpsd's JSON protocol (https://gpsd.io/gpsd_json.html), in a thread.

Connects over TCP, sends ``?WATCH``, turns TPV reports into ``GnssFix`` (with the accuracy of
the latest GST report) and reconnects with back-off when gpsd goes away. gpsd omits a field it
does not know rather than sending null, so an absent field means unknown (nan). Times: TPV
``time`` is the fix's UTC, ``t = time - stamp_latency_s``; ``fix.extra["t_arrival"]`` is the
arrival on navd's clock.
"""

from __future__ import annotations

import calendar
import dataclasses
import json
import math
import re
import select
import socket
import threading
from typing import Any

from navd.estimator.geo import enu_course
from navd.estimator.inputs import DEFAULT_FIX_STD_M, GnssFix
from navd.gnss.base import POLL_S, ThreadSource

SIGMA_PER_95_1D = 1.0 / 1.959964
SIGMA_PER_95_2D = 1.0 / 2.447747  # sqrt(-2 ln 0.05): 95 % of a circular 2-D normal

WATCH = b'?WATCH={"enable":true,"json":true}\n'
MAX_LINE = 1 << 16  # bytes; gpsd's longest reports (SKY with many satellites) are ~10 kB

_ISO = re.compile(r"^(\d{4})-(\d\d)-(\d\d)T(\d\d):(\d\d):(\d\d)(\.\d+)?Z$")


def parse_iso_time(s: str) -> float:
    """gpsd's ``2018-08-02T16:14:48.290Z`` to UTC epoch seconds (exact to the digit;
    datetime would round through microseconds, which is fine, but this is simpler)."""
    m = _ISO.match(s)
    if not m:
        raise ValueError(f"not a gpsd time: {s!r}")
    y, mo, d, hh, mm, ss = (int(g) for g in m.groups()[:6])
    frac = float(m.group(7)) if m.group(7) else 0.0
    return calendar.timegm((y, mo, d, hh, mm, ss)) + frac


def _num(report: dict, key: str) -> float:
    v = report.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return math.nan
    v = float(v)
    return v if math.isfinite(v) else math.nan


#: s, how long a TPV without a track waits for the complete report of its epoch: after a gap
#: gpsd can send two TPVs for one time, the first from GGA alone (no track, and a speed gpsd
#: differenced from positions), the second complete; one not completed goes out without speed
HOLD_S = 0.2
#: s, how far from a fix's time a GST report may be and still give its accuracy
GST_MAX_AGE_S = 1.5


def tpv_to_fix(
    tpv: dict,
    *,
    t_arrival: float,
    default_std_m: float = DEFAULT_FIX_STD_M,
    stamp_latency_s: float = 0.0,
    source: str = "gpsd",
    gst: tuple[float, float, float] | None = None,
) -> GnssFix | None:
    """One TPV report to a ``GnssFix`` (None without a usable ``time``). ``gst``: the latest
    GST report as (utc, lat std m, lon std m), used when within GST_MAX_AGE_S of the fix."""
    t_str = tpv.get("time")
    if not isinstance(t_str, str):
        return None
    try:
        utc = parse_iso_time(t_str)
    except ValueError:
        return None
    mode = tpv.get("mode")
    mode = mode if isinstance(mode, int) and not isinstance(mode, bool) and 0 <= mode <= 3 else 0
    lat, lon = _num(tpv, "lat"), _num(tpv, "lon")
    if mode < 2 or not (math.isfinite(lat) and math.isfinite(lon)):
        mode = min(mode, 1)
    # gpsd >= 3.20: altMSL and altHAE; older: alt (MSL). navd uses MSL, like NMEA GGA.
    alt = _num(tpv, "altMSL")
    if not math.isfinite(alt):
        alt = _num(tpv, "alt")
    se, sn, std_from = _horizontal_std(tpv, utc, gst, default_std_m)
    track = _num(tpv, "track")
    epd = _num(tpv, "epd")
    extra: dict[str, Any] = {
        "t_arrival": t_arrival,
        "utc": utc,
        "std_from": std_from,
        "device": tpv.get("device"),
    }
    for key in ("altHAE", "epv", "eph", "epx", "epy", "status", "ept"):
        if key in tpv:
            extra[key] = tpv[key]
    if math.isfinite(track):
        extra["track_deg"] = track
    return GnssFix(
        t=utc - stamp_latency_s,
        lat=lat,
        lon=lon,
        alt=alt,
        std_east=se,
        std_north=sn,
        speed=_num(tpv, "speed"),
        course=enu_course(track) if math.isfinite(track) else math.nan,
        std_speed=_num(tpv, "eps") * SIGMA_PER_95_1D,
        std_course=math.radians(epd) * SIGMA_PER_95_1D if math.isfinite(epd) else math.nan,
        mode=mode,
        source=source,
        extra=extra,
    )


def _horizontal_std(tpv: dict, utc: float, gst: tuple[float, float, float] | None,
                    default_std_m: float) -> tuple[float, float, str]:
    """(std east, std north, where from), m, 1 sigma. The receiver's own GST figures first; else
    gpsd's ``epx``/``epy`` (95 % on each axis: sigma = ep / 1.96), else ``eph`` (a 95 % 2-D
    radius: eph / 2.448 per axis); else the default. gpsd derives ep* from DOPs and a generic
    range error, several times the receiver's own figure (7 m against GST's 1.39 m on the
    simulated receiver), which would let 10 m multipath jumps through the gate."""
    epx, epy, eph = _num(tpv, "epx"), _num(tpv, "epy"), _num(tpv, "eph")
    if gst is not None and abs(gst[0] - utc) <= GST_MAX_AGE_S and gst[1] > 0 and gst[2] > 0:
        return gst[2], gst[1], "gst"  # east = longitude, north = latitude
    if math.isfinite(epx) and math.isfinite(epy) and epx > 0 and epy > 0:
        return epx * SIGMA_PER_95_1D, epy * SIGMA_PER_95_1D, "epx/epy"
    if math.isfinite(eph) and eph > 0:
        return eph * SIGMA_PER_95_2D, eph * SIGMA_PER_95_2D, "eph"
    return default_std_m, default_std_m, "default"


class GpsdSource(ThreadSource):
    """gpsd over TCP, in a thread, into ``out``.

    Counters: ``connects``, ``disconnects``, ``connect_failures``, ``reports`` (JSON objects),
    ``tpv``, ``fixes`` (pushed), ``bad_json``, ``no_time`` (TPV without time: gpsd sends those
    before a fix), ``queue_full``. ``gpsd_version`` after the first VERSION report.
    """

    name = "gpsd"

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 2947,
        out=None,
        *,
        device: str | None = None,
        default_std_m: float = DEFAULT_FIX_STD_M,
        stamp_latency_s: float = 0.0,
        push_no_fix: bool = True,
        uere_m: float | None = None,  # accepted for a uniform config; gpsd applies its own
        connect_timeout_s: float = 2.0,
        **kw,
    ):
        super().__init__(out, **kw)
        self.host, self.port = host, int(port)
        self.device = device
        self.default_std_m = float(default_std_m)
        self.stamp_latency_s = float(stamp_latency_s)
        self.push_no_fix = push_no_fix
        self.connect_timeout_s = connect_timeout_s
        self.gpsd_version: str | None = None
        self._gst: tuple[float, float, float] | None = None
        self._held: tuple[GnssFix, float] | None = None  # a TPV waiting for its epoch's rest
        self._sock: socket.socket | None = None
        self._sock_lock = threading.Lock()

    def __repr__(self) -> str:
        return f"GpsdSource({self.host!r}, {self.port})"

    def _watch_command(self) -> bytes:
        if self.device is None:
            return WATCH
        return ('?WATCH={"enable":true,"json":true,"device":%s}\n' % json.dumps(self.device)).encode()

    def _close(self) -> None:
        with self._sock_lock:
            sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass

    def _run(self) -> None:
        attempt = 0
        ever_connected = False
        while not self._stop.is_set():
            try:
                sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
            except OSError as exc:
                self.counters["connect_failures"] += 1
                self.last_error = f"{self.host}:{self.port}: {exc}"
                self._set_state("lost" if ever_connected else "connecting")
                if not self._backoff(attempt):
                    break
                attempt += 1
                continue
            with self._sock_lock:
                if self._stop.is_set():
                    sock.close()
                    break
                self._sock = sock
            ever_connected = True
            self.counters["connects"] += 1
            self._set_state("connected")
            self.last_report_time = self.clock()
            try:
                sock.sendall(self._watch_command())
                got_reports = self._read(sock)
            except OSError as exc:
                got_reports = False
                self.last_error = f"{self.host}:{self.port}: {exc}"
            self._close()
            if self._stop.is_set():
                break
            self.counters["disconnects"] += 1
            self._set_state("lost")
            # A session that delivered reports resets the back-off: gpsd restarted, come back
            # quickly. One that died at once (gpsd refusing us) backs off further.
            attempt = 0 if got_reports else attempt + 1
            if not self._backoff(attempt):
                break

    def _read(self, sock: socket.socket) -> bool:
        """Read reports until the connection ends or stop(); True if any report came."""
        sock.settimeout(None)
        buf = b""
        got = False
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([sock], [], [], POLL_S)
            except (OSError, ValueError):  # closed by stop() from another thread
                return got
            if not r:
                self._flush_held(self.clock())
                continue
            chunk = sock.recv(65536)
            if not chunk:
                self.last_error = f"{self.host}:{self.port}: gpsd closed the connection"
                self._flush_held(math.inf)
                return got
            buf += chunk
            *lines, buf = buf.split(b"\n")
            if len(buf) > MAX_LINE:
                self.counters["bad_json"] += 1
                buf = b""
            t_arrival = self.clock()
            for line in lines:
                if line.strip():
                    got = True
                    self._handle(line, t_arrival)
            self._flush_held(t_arrival)
        self._flush_held(math.inf)
        return got

    def _flush_held(self, now: float) -> None:
        """Send a held TPV whose epoch was not completed in time, without gpsd's speed."""
        held = self._held
        if held is not None and now >= held[1]:
            self._held = None
            fix = held[0]
            self._push(dataclasses.replace(fix, speed=math.nan, std_speed=math.nan))

    def _handle(self, line: bytes, t_arrival: float) -> None:
        self.counters["reports"] += 1
        self.last_report_time = t_arrival
        try:
            report = json.loads(line)
        except (ValueError, UnicodeDecodeError):
            self.counters["bad_json"] += 1
            return
        if not isinstance(report, dict):
            self.counters["bad_json"] += 1
            return
        cls = report.get("class")
        if cls == "VERSION":
            self.gpsd_version = str(report.get("release"))
            return
        if cls == "ERROR":
            self.last_error = f"gpsd: {report.get('message')}"
            return
        if cls == "GST":
            self._on_gst(report)
        elif cls == "TPV":
            self._on_tpv(report, line, t_arrival)

    def _on_gst(self, report: dict) -> None:
        """Keep the receiver's own 1-sigma figures for the TPVs that follow."""
        try:
            utc = parse_iso_time(report.get("time", ""))
        except (ValueError, TypeError):
            return
        lat_sd, lon_sd = _num(report, "lat"), _num(report, "lon")
        if math.isfinite(lat_sd) and math.isfinite(lon_sd):
            self._gst = (utc, lat_sd, lon_sd)

    def _on_tpv(self, report: dict, line: bytes, t_arrival: float) -> None:
        """One fix per epoch: a TPV without a track is held for its epoch's complete report
        (``HOLD_S``), which replaces it."""
        self.counters["tpv"] += 1
        fix = tpv_to_fix(
            report,
            t_arrival=t_arrival,
            default_std_m=self.default_std_m,
            stamp_latency_s=self.stamp_latency_s,
            source=f"gpsd:{report.get('device', '')}",
            gst=self._gst,
        )
        if fix is None:
            self.counters["no_time"] += 1
            if not (isinstance(report.get("mode"), int) and report["mode"] >= 2):
                self._set_state("no-fix")
            return
        self._set_state("fix" if fix.mode >= 2 else "no-fix")
        if not (fix.mode >= 2 or self.push_no_fix):
            return
        fix.extra["raw"] = line.decode("utf-8", "replace")
        held = self._held
        if held is not None:
            self._held = None
            if held[0].t == fix.t:
                self.counters["tpv_merged"] += 1  # the complete report of the held epoch
            else:  # another epoch: the held one was never completed
                self._push(dataclasses.replace(held[0], speed=math.nan, std_speed=math.nan))
        if fix.mode >= 2 and not math.isfinite(fix.course) and math.isfinite(fix.speed) and fix.speed > 0.5:
            # moving, but no track: probably the GGA-only first half of an epoch
            self._held = (fix, t_arrival + HOLD_S)
            return
        self._push(fix)
