"""Mapping a GNSS fix's UTC time of validity onto navd's clock (the CAN receive stamps).

navd's clock is the system clock as the CAN layer stamps received frames. A fix carries its
own UTC time of validity (the receiver's, already corrected for its stamping latency by the
parser) and the time it arrived (``fix.extra["t_arrival"]``, system clock). The two agree
when the computer's clock is disciplined: arrival = fix time + latency (+ a few ms of
transport). They do not when

* the computer's clock is not synchronised (no NTP/PPS on a car computer after a cold start),
* a recorded drive is replayed: canplayer re-stamps the CAN frames with the time of the
  replay while gpsfake replays the NMEA sentences with their recorded UTC times.

``GnssClock`` decides per fix. While |arrival - fix_time - latency| < ``max_sync_error_s`` the
fix time is used as is (``synced``). Otherwise it estimates the clock offset as the minimum of
``(arrival - fix_time)`` over the last ``window`` fixes, minus ``latency_s`` (the minimum,
because transport delays only ever add: the least-delayed fix is the best sample of the
offset), and maps ``t = fix_time + offset``. The offset is re-estimated from scratch when a
fix falls outside ``max_sync_error_s`` of the current mapping (the clock jumped, the replay
restarted): each such event is a re-sync, counted in ``resyncs``.

All times in UTC epoch seconds.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque

from ..inputs import GnssFix


class GnssClock:
    """Fix time -> navd time. See the module docstring.

    latency_s: the expected delay from a fix's time of validity to its arrival (s, >= 0);
    max_sync_error_s: the largest |arrival - fix_time - latency| still taken as "in sync";
    window: the number of recent fixes whose minimum delay gives the offset.
    """

    def __init__(self, latency_s: float, max_sync_error_s: float = 1.0, window: int = 20):
        if not (math.isfinite(latency_s) and latency_s >= 0):
            raise ValueError(f"latency_s must be finite and >= 0, got {latency_s!r}")
        if not (math.isfinite(max_sync_error_s) and max_sync_error_s > 0):
            raise ValueError(f"max_sync_error_s must be > 0, got {max_sync_error_s!r}")
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window!r}")
        self.latency_s = float(latency_s)
        self.max_sync_error_s = float(max_sync_error_s)
        self._delays: deque[float] = deque(maxlen=int(window))
        #: offset added to fix times (s); 0.0 while synced
        self.offset: float = 0.0
        #: True while the system clock agrees with GNSS time (fix times used as they are)
        self.synced: bool = True
        #: times the mapping was (re)established away from the current one
        self.resyncs: int = 0
        #: fixes mapped
        self.fixes: int = 0
        self._have_mapping = False

    def map_time(self, fix_time: float, arrival: float) -> float:
        """navd time of a fix with time of validity ``fix_time`` that arrived at ``arrival``."""
        if not (math.isfinite(fix_time) and math.isfinite(arrival)):
            return fix_time
        self.fixes += 1
        delay = arrival - fix_time
        if abs(delay - self.latency_s) < self.max_sync_error_s:
            if not self.synced:
                self.resyncs += 1
                self._delays.clear()
            self.synced = True
            self.offset = 0.0
            self._have_mapping = True
            return fix_time
        # out of sync: does the fix fit the current mapping?
        if self.synced or not self._have_mapping or abs(delay - self.latency_s - self.offset) >= self.max_sync_error_s:
            self.resyncs += 1
            self._delays.clear()
            self.synced = False
            self._have_mapping = True
        self._delays.append(delay)
        self.offset = min(self._delays) - self.latency_s
        return fix_time + self.offset

    def map_fix(self, fix: GnssFix, arrival: float | None = None) -> GnssFix:
        """The fix with ``t`` on navd's clock (arrival default: ``fix.extra['t_arrival']``);
        the original time stays in ``extra['t_gnss']``."""
        if arrival is None:
            arrival = fix.extra.get("t_arrival", math.nan) if fix.extra else math.nan
        t = self.map_time(fix.t, float(arrival))
        if t == fix.t:
            return fix
        extra = dict(fix.extra or {})
        extra["t_gnss"] = fix.t
        return dataclasses.replace(fix, t=t, extra=extra)

    def status(self) -> dict:
        return {"gnss_clock_synced": self.synced, "gnss_clock_offset_s": self.offset,
                "gnss_clock_resyncs": self.resyncs}


__all__ = ["GnssClock"]
