"""Hard sanity checks on GNSS fixes, before the filter's chi-square gate, and the floor of the
accuracy a receiver may claim.

A fix failing one of these is impossible rather than merely unlikely, so it never reaches the
filter (where a few of them in a row could still pass a gate widened by a long outage).

A fix claiming to be better than its receiver can be (a GST std of 1e-300, an HDOP of 0.0001)
is not impossible, only dishonest: ``FixSanity.floor`` raises its std to the source's
``min_std_m`` (``gnss.sources[]``), once, for every fix whatever its source, before the checks
(``navd.app.pipeline``). Believed as given, two seconds of such fixes collapse the position
covariance and the correlations with it, so the filter then gates the honest fixes that follow.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

from navd.estimator.inputs import GnssFix

#: the reasons ``FixSanity.check`` returns, in the order they are tested
REASONS = ("no-fix", "range", "accuracy", "speed", "time-backwards", "stale")

DEFAULTS: dict[str, float] = {
    "max_speed": 100.0,  # m/s: reported speed, and speed implied by two consecutive fixes
    "max_std_m": 100.0,  # m: a larger 1-sigma horizontal accuracy is no fix worth having
    "max_age_s": 2.0,  # s: arrival minus time of validity; older fixes are stale
    "min_mode": 2,  # 2D fixes are kept (the filter is planar)
    "sources": (),  # navd's gnss.sources: each source's min_std_m
}

#: m, per axis: the best horizontal 1-sigma a standalone (code-phase, no RTK) receiver may
#: claim, for a source whose configuration does not say (``GnssSourceConfig.min_std_m``)
DEFAULT_MIN_STD_M = 0.5


def _get(config: Any, key: str) -> Any:
    if config is None:
        return DEFAULTS[key]
    if isinstance(config, Mapping):
        return config.get(key, DEFAULTS[key])
    return getattr(config, key, DEFAULTS[key])


class FixSanity:
    """``check(fix) -> None`` when the fix is sane, else the reason (one of ``REASONS``).

    config: a mapping or an object (navd's ``gnss`` config section) with any of
    ``max_speed`` (m/s, 100), ``max_std_m`` (m, 100), ``max_age_s`` (s, 2; ``stale`` needs
    ``fix.extra["t_arrival"]`` on the same clock as ``fix.t``), ``min_mode`` (2), ``sources``
    (each with ``type`` and ``min_std_m``, for ``floor``).
    Counters: ``counts`` (rejections by reason), ``accepted``, ``floored`` (fixes whose claimed
    accuracy ``floor`` raised).
    """

    #: consecutive implied-speed rejections after which the reference fix is dropped: if the
    #: reference itself was the outlier, good fixes must not be rejected for ever
    RESET_AFTER = 5

    def __init__(self, config: Any = None):
        self.max_speed = float(_get(config, "max_speed"))
        self.max_std_m = float(_get(config, "max_std_m"))
        self.max_age_s = float(_get(config, "max_age_s"))
        self.min_mode = int(_get(config, "min_mode"))
        for key in ("max_speed", "max_std_m", "max_age_s"):
            if not getattr(self, key) > 0:
                raise ValueError(f"FixSanity: gnss.{key} must be > 0, got {getattr(self, key)!r}")
        # the floor per source type (a fix's source is "TYPE" or "TYPE:detail"); two sources of
        # one type share the lower floor; a fix of no configured type gets the lowest of all
        self.min_std: dict[str, float] = {}
        for src in _get(config, "sources") or ():
            kind = str(_get_of(src, "type", ""))
            lo = float(_get_of(src, "min_std_m", DEFAULT_MIN_STD_M))
            if not (math.isfinite(lo) and lo > 0):
                raise ValueError(f"FixSanity: gnss.sources[].min_std_m must be > 0, got {lo!r}")
            self.min_std[kind] = min(lo, self.min_std.get(kind, math.inf))
        self.min_std_other = min(self.min_std.values(), default=DEFAULT_MIN_STD_M)
        self.counts: Counter[str] = Counter()
        self.accepted = 0
        self.floored = 0
        self._last: GnssFix | None = None
        self._jump_rejects = 0

    def reset(self) -> None:
        """Forget the last fix (after a filter reset or a source restart)."""
        self._last = None
        self._jump_rejects = 0

    def floor(self, fix: GnssFix) -> GnssFix:
        """The fix with its horizontal std raised to its source's ``min_std_m`` where it claims
        less (the same object when it does not). Only a claim in (0, floor) is raised: a zero,
        negative or missing std is the checks' ``accuracy`` rejection."""
        kind = fix.source.partition(":")[0]
        lo = self.min_std.get(kind, self.min_std_other)
        e, n = fix.std_east, fix.std_north
        if not (0.0 < e < lo or 0.0 < n < lo):
            return fix
        self.floored += 1
        return replace(fix, std_east=lo if 0.0 < e < lo else e, std_north=lo if 0.0 < n < lo else n)

    def check(self, fix: GnssFix) -> str | None:
        reason = self._reason(fix)
        if reason is None:
            self.accepted += 1
            self._last = fix
            self._jump_rejects = 0
        else:
            self.counts[reason] += 1
        return reason

    def _reason(self, fix: GnssFix) -> str | None:
        if fix.mode < self.min_mode:
            return "no-fix"
        lat, lon = fix.lat, fix.lon
        if not (math.isfinite(lat) and math.isfinite(lon) and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            return "range"
        if math.isfinite(fix.alt) and not -1000.0 <= fix.alt <= 20000.0:
            return "range"
        if not math.isfinite(fix.t):
            return "range"
        for std in (fix.std_east, fix.std_north):
            if not (math.isfinite(std) and 0.0 < std <= self.max_std_m):
                return "accuracy"
        if math.isfinite(fix.speed) and not 0.0 <= fix.speed <= self.max_speed:
            return "speed"
        last = self._last
        if last is not None:
            dt = fix.t - last.t
            if dt <= 0.0:
                return "time-backwards"
            # Implied speed, with 3 sigma of both fixes' accuracy as slack so that a standing
            # car with a noisy receiver is never flagged.
            d = _distance_m(last.lat, last.lon, lat, lon)
            slack = 3.0 * math.hypot(max(last.std_east, last.std_north), max(fix.std_east, fix.std_north))
            if d - slack > self.max_speed * dt:
                self._jump_rejects += 1
                if self._jump_rejects >= self.RESET_AFTER:
                    self._last = None  # accept the next one as the new reference
                return "speed"
        t_arr = fix.extra.get("t_arrival") if fix.extra else None
        if t_arr is not None and math.isfinite(t_arr) and t_arr - fix.t > self.max_age_s:
            return "stale"
        return None


def _get_of(src: Any, key: str, default: Any) -> Any:
    if isinstance(src, Mapping):
        return src.get(key, default)
    return getattr(src, key, default)


def _distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle distance on a sphere of the mean earth radius (m): a coarse check only."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    h = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2.0 * 6371008.8 * math.asin(min(1.0, math.sqrt(h)))
