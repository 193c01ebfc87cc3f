"""A GNSS fix's UTC time of validity mapped onto navd's clock (the CAN receive stamps).

The two agree when the computer's clock is disciplined; they do not on a car computer without
NTP after a cold start, nor in a replay (canplayer re-stamps the CAN frames with the replay's
time while gpsfake keeps the recorded UTC). ``GnssClock`` then maps by the clock offset it
estimates from the fixes' arrival times.
"""

from __future__ import annotations

import dataclasses
import math

from navd.estimator.inputs import GnssFix


class GnssClock:
    """Fix time -> navd time, decided per fix; all times in UTC epoch seconds.

    While |arrival - fix_time - latency_s| < ``max_sync_error_s`` the fix time is used as is
    (``synced``). Otherwise ``t = fix_time + offset``, the offset being the least
    ``arrival - fix_time`` seen, minus ``latency_s``: transport delays only ever add, so the
    least-delayed fix is the best sample. That least delay may rise only at ``drift_rate``
    (s/s: a computer clock's drift, 100 ppm), never by a window forgetting it: under load, when
    every fix of a few seconds comes late, a windowed minimum crept up with the delays and
    mapped every later fix late (measured: the RAV4 drive in UML starved by other jobs, 0.6 ->
    1.2 m). The offset is re-estimated from scratch (a re-sync, counted in ``resyncs``; the
    first mapping counts as one) when a fix arrives earlier than the mapping allows by
    ``max_sync_error_s`` (the clock jumped, the replay restarted), or when ``late_resync``
    fixes in a row arrive later than it by as much (fewer are transport delays, counted in
    ``late``).
    """

    def __init__(self, latency_s: float, max_sync_error_s: float = 1.0, late_resync: int = 5,
                 drift_rate: float = 1e-4):
        if not (math.isfinite(latency_s) and latency_s >= 0):
            raise ValueError(f"latency_s must be finite and >= 0, got {latency_s!r}")
        if not (math.isfinite(max_sync_error_s) and max_sync_error_s > 0):
            raise ValueError(f"max_sync_error_s must be > 0, got {max_sync_error_s!r}")
        self.latency_s = float(latency_s)
        self.max_sync_error_s = float(max_sync_error_s)
        self.drift_rate = float(drift_rate)
        self._min_delay = math.inf
        self._min_at = math.nan  # arrival time at which _min_delay was last advanced
        #: offset added to fix times (s); 0.0 while synced
        self.offset: float = 0.0
        #: True while the system clock agrees with GNSS time (fix times used as they are)
        self.synced: bool = True
        #: times the mapping was (re)established away from the current one
        self.resyncs: int = 0
        #: fixes mapped
        self.fixes: int = 0
        self._have_mapping = False
        #: fixes later than the mapping by max_sync_error_s or more (delayed in transport)
        self.late: int = 0
        self.late_resync = int(late_resync)
        self._late_run = 0

    def map_time(self, fix_time: float, arrival: float) -> float:
        """navd time of a fix with time of validity ``fix_time`` that arrived at ``arrival``."""
        if not (math.isfinite(fix_time) and math.isfinite(arrival)):
            return fix_time
        self.fixes += 1
        delay = arrival - fix_time
        if abs(delay - self.latency_s) < self.max_sync_error_s:
            if not self.synced:
                self.resyncs += 1
                self._min_delay = math.inf
            self.synced = True
            self.offset = 0.0
            self._have_mapping = True
            return fix_time
        # out of sync. A fix earlier than the mapping allows (beyond max_sync_error_s) means
        # the clocks jumped: re-sync at once. A later one is most likely just delayed in
        # transport (a descheduled thread, a buffering gpsd): only a run of late_resync of them
        # in a row means the offset really grew.
        resync = self.synced or not self._have_mapping
        if not resync:
            err = delay - self.latency_s - self.offset
            if err <= -self.max_sync_error_s:
                resync = True
            elif err >= self.max_sync_error_s:
                self._late_run += 1
                self.late += 1
                resync = self._late_run >= self.late_resync
            else:
                self._late_run = 0
        if resync:
            self.resyncs += 1
            self._min_delay = math.inf
            self._late_run = 0
            self.synced = False
            self._have_mapping = True
        if math.isfinite(self._min_delay):
            # the least delay may rise only as fast as a computer clock drifts
            allowed = self._min_delay + self.drift_rate * max(0.0, arrival - self._min_at)
            self._min_delay = min(delay, allowed)
        else:
            self._min_delay = delay
        self._min_at = arrival
        self.offset = self._min_delay - self.latency_s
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
