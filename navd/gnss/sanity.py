"""Hard sanity checks on GNSS fixes before the filter's chi-square gate, and the floor of the
accuracy a receiver may claim. A fix failing a check is impossible rather than unlikely, so it
never reaches the filter (where a few in a row could pass a gate widened by a long outage). A
claim better than the receiver can be (a GST std of 1e-300) is dishonest rather than
impossible: ``FixSanity.floor`` raises it to the source's ``min_std_m``, for every fix before
the checks; believed, two seconds of them collapse the covariance and the honest fixes that
follow are gated.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import replace

from navd.config import GnssConfig
from navd.estimator.inputs import GnssFix

#: the reasons ``FixSanity.check`` returns, in the order they are tested
REASONS = ("no-fix", "range", "accuracy", "speed", "time-backwards", "stale")

#: m, per axis: the best horizontal 1-sigma a standalone (code-phase, no RTK) receiver may
#: claim, for a source whose configuration does not say (``GnssSourceConfig.min_std_m``)
DEFAULT_MIN_STD_M = 0.5


class FixSanity:
    """``check(fix) -> None`` when the fix is sane, else the reason (one of ``REASONS``).

    config: navd's ``gnss`` section: its ``max_speed`` (m/s: reported, and implied by two
    consecutive fixes) and each source's ``type`` and ``min_std_m`` (for ``floor``); None: the
    section's defaults with no source. The other limits are not in the config file; a caller
    (a test) may tighten them: ``max_std_m`` (m: a larger 1-sigma is no fix worth having),
    ``max_age_s`` (s, arrival minus time of validity; ``stale`` needs ``fix.extra["t_arrival"]``
    on the clock of ``fix.t``), ``min_mode`` (2: 2D fixes are kept, the filter is planar).
    Counters: ``counts`` (rejections by reason), ``accepted``, ``floored`` (fixes whose claimed
    accuracy ``floor`` raised).
    """

    #: consecutive implied-speed rejections after which the reference fix is dropped: if the
    #: reference itself was the outlier, good fixes must not be rejected for ever
    RESET_AFTER = 5

    def __init__(self, config: GnssConfig | None = None, *, max_std_m: float = 100.0, max_age_s: float = 2.0,
                 min_mode: int = 2):
        if config is None:
            config = GnssConfig(sources=())
        self.max_speed = float(config.max_speed)
        self.max_std_m = float(max_std_m)
        self.max_age_s = float(max_age_s)
        self.min_mode = int(min_mode)
        for key in ("max_speed", "max_std_m", "max_age_s"):
            if not getattr(self, key) > 0:
                raise ValueError(f"FixSanity: gnss.{key} must be > 0, got {getattr(self, key)!r}")
        # the floor per source type (a fix's source is "TYPE" or "TYPE:detail"); two sources of
        # one type share the lower floor; a fix of no configured type gets the lowest of all
        self.min_std: dict[str, float] = {}
        for src in config.sources:
            kind = str(src.type)
            lo = float(src.min_std_m)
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


def _distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle distance on a sphere of the mean earth radius (m): a coarse check only."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    h = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2.0 * 6371008.8 * math.asin(min(1.0, math.sqrt(h)))
