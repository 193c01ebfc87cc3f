"""The alerts (slip, skid, traction, GNSS and estimate health), computed from the estimates.
No I/O.

Every alert is a latch (``Latch``: a threshold with a hysteresis and minimum durations to
raise and to clear, all in ``AlertConfig``, the ``alerts`` configuration section) with a level:
0 inactive, 1 advisory, 2 warning, 3 critical (the threshold exceeded by 1x, 1.5x and 2x of
its margin). ``AlertEngine`` has one method per alert, which says what raises it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from navd.ranges import ranged

ALERT_NAMES = (
    "SKID",
    "SLIP_FRONT",
    "SLIP_REAR",
    "TRACTION_RISK_FRONT",
    "TRACTION_RISK_REAR",
    "GNSS_LOST",
    "ESTIMATE_DEGRADED",
)

#: why ESTIMATE_DEGRADED is raised (``AlertEngine.degraded_reasons``), in the order tested
DEGRADED_REASONS = ("position std", "gnss gated", "filter reset", "gnss jump suspected", "can inputs stale")


@dataclass(frozen=True)
class AlertConfig:
    """Thresholds of the alerts (the ``alerts`` configuration section). Times in s."""

    #: minimum speed (m/s) for the slip and traction alerts
    min_speed: float = ranged(3.0, 0.1, 50, "m/s")
    #: SKID: R / nominal above this (the paper's signature) ...
    skid_r_rel: float = ranged(1.3, 1.01, 10, "")
    #: ... or R / nominal rising faster than this (1/s)
    skid_r_rate: float = ranged(1.0, 0.01, 100, "1/s")
    skid_min_on_s: float = ranged(0.02, 0, 10, "s")
    skid_min_off_s: float = ranged(0.5, 0, 60, "s")
    #: SLIP_*: |slip angle| threshold (deg), cleared below slip_deg - slip_hysteresis_deg
    slip_deg: float = ranged(4.0, 0.1, 45, "deg")
    slip_hysteresis_deg: float = ranged(0.5, 0, 10, "deg")
    slip_min_on_s: float = ranged(0.2, 0, 10, "s")
    slip_min_off_s: float = ranged(0.5, 0, 60, "s")
    #: ... of the slip angle a dual-antenna fix measured while it is at most this old (s), else
    #: of the estimate's
    slip_gnss_max_age_s: float = ranged(0.3, 0, 5, "s")
    #: TRACTION_RISK_*: stiffness below this fraction of its learned value ...
    traction_ratio: float = ranged(0.5, 0.01, 0.99, "")
    #: ... while the lateral acceleration (m/s^2) is above this
    traction_min_lat_acc: float = ranged(2.0, 0.1, 20, "m/s^2")
    traction_min_on_s: float = ranged(0.5, 0, 10, "s")
    traction_min_off_s: float = ranged(1.0, 0, 60, "s")
    #: time constant (s) of the learned stiffness average
    traction_learn_tau_s: float = ranged(30.0, 1, 3600, "s")
    #: GNSS_LOST: no fix for this long (s)
    gnss_lost_s: float = ranged(2.0, 0.1, 60, "s")
    #: ESTIMATE_DEGRADED thresholds
    degraded_std_m: float = ranged(5.0, 0.1, 1000, "m")
    degraded_gated: int = ranged(5, 1, 1000, "")
    degraded_reset_hold_s: float = ranged(5.0, 0, 600, "s")

    def validate(self) -> list[tuple[str, str]]:
        """Problems as (key, reason); empty when valid. The relations between keys: each key's
        own range is its field's (navd.ranges), which the config loader checks first."""
        out = []
        if not self.slip_hysteresis_deg < self.slip_deg:
            out.append(("slip_hysteresis_deg", "must be below slip_deg"))
        return out


class Latch:
    """A boolean condition with minimum on/off durations (debounce both ways)."""

    __slots__ = ("min_on", "min_off", "active", "_since")

    def __init__(self, min_on: float, min_off: float):
        self.min_on = min_on
        self.min_off = min_off
        self.active = False
        self._since: float | None = None  # when the condition started to disagree with active

    def update(self, t: float, condition: bool) -> bool:
        if condition == self.active:
            self._since = None
            return self.active
        if self._since is None:
            self._since = t
        if t - self._since >= (self.min_on if condition else self.min_off):
            self.active = condition
            self._since = None
        return self.active


def _level(excess: float) -> int:
    """Level from the relative exceedance of a threshold (0 = at the threshold)."""
    if excess >= 1.0:
        return 3
    if excess >= 0.5:
        return 2
    return 1


class AlertEngine:
    """Evaluates the alerts at each output step from an estimate (see ``navd.estimator.core``)."""

    def __init__(self, config: AlertConfig, c_af0: float, c_ar0: float):
        c = config
        self.config = c
        self.latches = {
            "SKID": Latch(c.skid_min_on_s, c.skid_min_off_s),
            "SLIP_FRONT": Latch(c.slip_min_on_s, c.slip_min_off_s),
            "SLIP_REAR": Latch(c.slip_min_on_s, c.slip_min_off_s),
            "TRACTION_RISK_FRONT": Latch(c.traction_min_on_s, c.traction_min_off_s),
            "TRACTION_RISK_REAR": Latch(c.traction_min_on_s, c.traction_min_off_s),
            "GNSS_LOST": Latch(0.0, 0.0),
            "ESTIMATE_DEGRADED": Latch(0.0, 1.0),
        }
        self.levels = dict.fromkeys(ALERT_NAMES, 0)
        self.learned_c = [c_af0, c_ar0]
        self._prev: tuple[float, float] | None = None  # (t, R_rel) for the R rate
        self._r_rate = 0.0
        #: the DEGRADED_REASONS that hold at the last update (empty while none does)
        self.degraded_reasons: tuple[str, ...] = ()
        self._state = self._snapshot()

    def _snapshot(self) -> dict[str, tuple[bool, int]]:
        return {n: (self.latches[n].active, self.levels[n]) for n in ALERT_NAMES}

    def state(self) -> dict[str, tuple[bool, int]]:
        """{alert name: (active, level)} as the last ``update`` left them. The same dict until
        an update changes an alert's activity or level (taken four times an output step,
        built only then): read it, do not modify it."""
        return self._state

    def update(self, t: float, est: dict, health: dict | None = None) -> list[tuple[str, bool, int]]:
        """Evaluate all alerts at time t from an estimate (``Estimator.estimate``) and the
        core's ``health()`` (None: ``est`` holds its keys too); returns the changes as
        (name, active, level)."""
        before = self._state
        levels_before = tuple(self.levels.values())
        moving = est["speed"] > self.config.min_speed
        dt = 0.0 if self._prev is None else max(0.0, t - self._prev[0])
        h = est if health is None else health
        self._skid(t, dt, est, moving)
        self._slip(t, est, moving)
        self._traction(t, dt, est, moving)
        self._gnss_lost(t, h)
        self._degraded(t, est, h)
        if tuple(self.levels.values()) == levels_before and all(
                self.latches[n].active == before[n][0] for n in ALERT_NAMES):
            return []  # the usual step: nothing changed, and state() stays the same dict
        after = self._state = self._snapshot()
        return [(n, after[n][0], after[n][1]) for n in ALERT_NAMES if after[n][0] != before[n][0]]

    def _skid(self, t: float, dt: float, est: dict, moving: bool) -> None:
        """SKID: the core's front-wheel lock flag (``navd.estimator.control.wheels``), or the
        paper's signature: R far above nominal (skid_r_rel) or rising fast (skid_r_rate, 1/s of
        R/nominal)."""
        c = self.config
        speed = est["speed"]
        r_rel = est["R_rel"]
        if dt > 0.0:
            raw = (r_rel - self._prev[1]) / dt
            # light smoothing (0.1 s) so one noisy step cannot raise it
            a = min(1.0, dt / 0.1)
            self._r_rate += a * (raw - self._r_rate)
        self._prev = (t, r_rel)
        locked = bool(est.get("wheel_locked", False))
        r_high = r_rel > c.skid_r_rel
        r_fast = self._r_rate > c.skid_r_rate
        skid = self.latches["SKID"].update(t, moving and (locked or r_high or r_fast) or (locked and speed > 1.0))
        self.levels["SKID"] = (3 if locked else _level((r_rel - 1.0) / (c.skid_r_rel - 1.0) - 1.0)) if skid else 0

    def _slip(self, t: float, est: dict, moving: bool) -> None:
        """SLIP_FRONT / SLIP_REAR: |slip angle| beyond the linear tyre region (slip_deg). The
        angle a dual-antenna fix measured while it is fresh (the estimate has it then, else
        NaN), else the estimate's: the model's linear tyres cannot follow a rear slide
        (``GnssUpdate._measured_slip``)."""
        c = self.config
        for name, key, measured in (("SLIP_FRONT", "alpha_f", "alpha_f_gnss"), ("SLIP_REAR", "alpha_r", "alpha_r_gnss")):
            mag = abs(math.degrees(est.get(measured, math.nan)))
            if mag != mag:
                mag = abs(math.degrees(est[key]))
            latch = self.latches[name]
            thr = c.slip_deg if not latch.active else c.slip_deg - c.slip_hysteresis_deg
            on = latch.update(t, moving and mag > thr)
            self.levels[name] = _level((mag - c.slip_deg) / c.slip_deg) if on else 0

    def _traction(self, t: float, dt: float, est: dict, moving: bool) -> None:
        """TRACTION_RISK_FRONT / _REAR: a stiffness below traction_ratio x its learned value,
        judged (and learned, slowly) only while the lateral acceleration exceeds
        traction_min_lat_acc: on a straight road the stiffnesses are unobservable."""
        c = self.config
        lat_acc = abs(est["speed"] * est["yaw_rate"])
        excited = moving and lat_acc > c.traction_min_lat_acc
        for i, (name, key) in enumerate((("TRACTION_RISK_FRONT", "C_af"), ("TRACTION_RISK_REAR", "C_ar"))):
            value = est[key]
            latch = self.latches[name]
            ratio = value / self.learned_c[i]
            on = latch.update(t, excited and ratio < c.traction_ratio)
            if excited and not on and ratio > c.traction_ratio:
                # learn only from healthy, excited samples; the estimate is unobservable otherwise
                self.learned_c[i] += (value - self.learned_c[i]) * min(1.0, dt / c.traction_learn_tau_s)
            self.levels[name] = _level((c.traction_ratio - ratio) / c.traction_ratio) if on else 0

    def _gnss_lost(self, t: float, h: dict) -> None:
        """GNSS_LOST: no fix that passed the sanity checks for gnss_lost_s after GNSS was
        seen. Fixes that come but are gated (multipath) are not lost: ESTIMATE_DEGRADED."""
        since = h.get("gnss_age_s", math.inf)
        had = h.get("gnss_seen", False)
        lost = self.latches["GNSS_LOST"].update(t, bool(had) and since > self.config.gnss_lost_s)
        self.levels["GNSS_LOST"] = 2 if lost else 0

    def _degraded(self, t: float, est: dict, h: dict) -> None:
        """ESTIMATE_DEGRADED, for the DEGRADED_REASONS (kept in ``degraded_reasons``); level 3
        for twice degraded_std_m or a suspected GNSS jump (the core dead-reckons then)."""
        c = self.config
        std_pos = max(est["std_x"], est["std_y"])
        reasons = (
            std_pos > c.degraded_std_m,
            h.get("gnss_gated_run", 0) >= c.degraded_gated,
            t - h.get("last_reset_t", -math.inf) < c.degraded_reset_hold_s,
            h.get("gnss_jump_suspect", False),
            bool(h.get("inputs_stale")),  # a steer or wheel input no longer drives the model
        )
        degraded = any(reasons)
        self.degraded_reasons = tuple(n for n, on in zip(DEGRADED_REASONS, reasons) if on) if degraded else ()
        deg = self.latches["ESTIMATE_DEGRADED"].update(t, degraded)
        self.levels["ESTIMATE_DEGRADED"] = (3 if std_pos > 2 * c.degraded_std_m or reasons[3] else 2) if deg else 0
